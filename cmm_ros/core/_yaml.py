"""Old name of :mod:`cmm_ros.core.yaml_io` (issue 15 made it public).

Kept only so that code written against the old name (cmm_ros/session.py until its split
lands, branches in flight) still imports; new code imports :mod:`cmm_ros.core.yaml_io`.
"""

from .yaml_io import *  # noqa: F401,F403
from .yaml_io import __all__  # noqa: F401
