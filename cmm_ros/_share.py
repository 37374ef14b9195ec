"""Where the package's data files (config/, launch/) are, installed or in the source tree.

``setup.py`` installs ``config/*.yaml``, ``config/artifacts``, ``config/plans`` and
``config/foxglove`` under ``share/cmm_ros/`` (colcon: ``install/cmm_ros/share/cmm_ros``,
pip: ``<prefix>/share/cmm_ros``). :func:`config_dir` looks, in this order, in

1. the source tree this module belongs to (``<repo>/config``, an editable/dev install,
   so that edits to the files are seen at once);
2. the ament index (``get_package_share_directory('cmm_ros')``, a sourced ROS or colcon
   install, ``AMENT_PREFIX_PATH``);
3. the share directory of this module's install prefix (``.../lib/python3.X/site-packages``
   -> ``.../share/cmm_ros``) and of ``sys.prefix``.
"""

from __future__ import annotations

import sys
from pathlib import Path

__all__ = ['config_dir', 'share_candidates']

PACKAGE = 'cmm_ros'


def share_candidates() -> list[Path]:
    """Candidate ``config`` directories, in lookup order (not checked for existence)."""
    here = Path(__file__).resolve().parent
    out = [here.parent / 'config']
    try:
        from ament_index_python.packages import get_package_share_directory
        out.append(Path(get_package_share_directory(PACKAGE)) / 'config')
    except Exception:  # noqa: BLE001 (not installed, not in the index, no ament_index)
        pass
    # <prefix>/lib/python3.X/site-packages/cmm_ros -> <prefix>/share/cmm_ros
    if len(here.parents) > 3 and here.parents[0].name == 'site-packages':
        out.append(here.parents[3] / 'share' / PACKAGE / 'config')
    out.append(Path(sys.prefix) / 'share' / PACKAGE / 'config')
    return out


def config_dir(required: str = 'artifacts') -> Path:
    """The first candidate ``config`` directory holding ``required`` (a file or folder).

    Falls back to the source-tree path (which then names the missing file in errors).
    """
    cands = share_candidates()
    for cand in cands:
        if (cand / required).exists():
            return cand
    return cands[0]
