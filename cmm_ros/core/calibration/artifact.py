"""Reference artifacts, artifact poses and probing plans (pure numpy, SI units).

An **artifact** is a rigid set of sphere centres with calibrated coordinates in the
artifact's own frame (a ball plate: a planar grid, z = 0) and a standard uncertainty
per coordinate from its calibration certificate. Its **pose** on the machine
(rotation ``R`` and translation ``t``: ``X = R c + t`` in ``cmm_frame``) is unknown to
the calibration, which estimates it jointly with the machine parameters.

The probe is modelled as a point: probing a sphere means moving the probe to the
sphere's centre. A **plan** is the list of targets (probe positions in ``cmm_frame``,
m) with a dwell time (s) and a label ``(pose, sphere)`` per target; a session
replays it and records the interferometer readings.

File formats (YAML, SI units)::

    artifact:                      # config/artifacts/*.yaml
      name: ball_plate_5x5_20mm
      kind: ball_plate
      uncertainty: 5.0e-08         # standard uncertainty per coordinate, m
      centres: [[x, y, z], ...]    # calibrated coordinates in the artifact frame, m

    name: ...                      # config/plans/*.yaml (the format of cmm session --plan)
    artifact: ../artifacts/ball_plate_5x5_20mm.yaml   # relative to the plan file
    targets:
      - {name: pose0/sphere00, point: [x, y, z], dwell: 0.3}

The label of a target is its name ``pose<k>/sphere<j>``; targets with other names
(transit points) are not probing targets. The session embeds the plan (names,
points, dwells) in the bag, so a recorded session labels itself.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from ..arrays import FloatArray, IntArray
from ..yaml_io import read_yaml

__all__ = [
    'ArtifactError',
    'Artifact',
    'Pose',
    'Plan',
    'ball_plate',
    'load_artifact',
    'rotation_matrix',
    'rotation_vector',
    'best_fit_rigid',
    'standard_plate_poses',
    'make_plan',
    'load_plan',
    'plan_from_targets',
    'target_name',
    'parse_target_name',
]


class ArtifactError(ValueError):
    """A malformed artifact, pose or plan; the message names the offending value."""


# --------------------------------------------------------------------- rotations
def rotation_matrix(rotvec: Any) -> FloatArray:
    """Rotation matrices from rotation vectors (Rodrigues), batched.

    Parameters
    ----------
    rotvec : (3,) or (N, 3) array_like, rad
        Axis times angle.

    Returns
    -------
    (3, 3) or (N, 3, 3) float array
    """
    r = np.asarray(rotvec, dtype=float)
    single = r.ndim == 1
    r = np.atleast_2d(r)
    if r.shape[-1] != 3 or r.ndim != 2:
        raise ArtifactError(f'rotation vector must have shape (3,) or (N, 3), got {r.shape}')
    theta = np.linalg.norm(r, axis=1)
    small = theta < 1e-8
    safe = np.where(small, 1.0, theta)
    k = r / safe[:, None]
    kx = np.zeros((r.shape[0], 3, 3))
    kx[:, 0, 1], kx[:, 0, 2] = -k[:, 2], k[:, 1]
    kx[:, 1, 0], kx[:, 1, 2] = k[:, 2], -k[:, 0]
    kx[:, 2, 0], kx[:, 2, 1] = -k[:, 1], k[:, 0]
    s = np.sin(theta)[:, None, None]
    c = (1.0 - np.cos(theta))[:, None, None]
    out = np.eye(3) + s * kx + c * (kx @ kx)
    # second-order series for tiny angles (exact to O(theta^3))
    rx = np.zeros_like(kx)
    rx[:, 0, 1], rx[:, 0, 2] = -r[:, 2], r[:, 1]
    rx[:, 1, 0], rx[:, 1, 2] = r[:, 2], -r[:, 0]
    rx[:, 2, 0], rx[:, 2, 1] = -r[:, 1], r[:, 0]
    series = np.eye(3) + rx + 0.5 * (rx @ rx)
    out = np.where(small[:, None, None], series, out)
    return out[0] if single else out


def rotation_vector(matrix: Any) -> FloatArray:
    """Rotation vector (rad) of one rotation matrix (3, 3); inverse of :func:`rotation_matrix`."""
    m = np.asarray(matrix, dtype=float)
    if m.shape != (3, 3):
        raise ArtifactError(f'rotation matrix must have shape (3, 3), got {m.shape}')
    cos = np.clip((np.trace(m) - 1.0) / 2.0, -1.0, 1.0)
    theta = math.acos(cos)
    w = np.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]])
    if theta < 1e-8:
        return 0.5 * w
    if math.pi - theta < 1e-6:
        # axis from the symmetric part (angle ~ pi)
        b = (m + np.eye(3)) / 2.0
        axis = b[int(np.argmax(np.diag(b)))]
        axis = axis / np.linalg.norm(axis)
        return theta * axis
    return theta / (2.0 * math.sin(theta)) * w


def best_fit_rigid(source: Any, target: Any) -> tuple[FloatArray, FloatArray]:
    """Least-squares rigid motion mapping ``source`` onto ``target`` (Kabsch).

    Parameters
    ----------
    source, target : (N, 3) array_like, m, N >= 3 non-collinear

    Returns
    -------
    R : (3, 3) float array
    t : (3,) float array, m
        ``target ~ source @ R.T + t``.
    """
    p = np.asarray(source, dtype=float)
    q = np.asarray(target, dtype=float)
    if p.shape != q.shape or p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 3:
        raise ArtifactError(
            f'best_fit_rigid needs two (N, 3) arrays with N >= 3, got {p.shape} and {q.shape}')
    pc, qc = p.mean(axis=0), q.mean(axis=0)
    h = (p - pc).T @ (q - qc)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return r, qc - r @ pc


# --------------------------------------------------------------------- artifact
def _finite_array(name: str, value: Any, shape_tail: tuple[int, ...]) -> FloatArray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ArtifactError(f'{name} must be numbers, got {value!r}') from exc
    if arr.shape[1:] != shape_tail or arr.ndim != 1 + len(shape_tail):
        raise ArtifactError(f'{name} must have shape (N, {", ".join(map(str, shape_tail))}), '
                            f'got {arr.shape}')
    bad = np.argwhere(~np.isfinite(arr))
    if bad.size:
        raise ArtifactError(f'{name}{bad[0].tolist()} must be finite, got {arr[tuple(bad[0])]!r}')
    return arr


@dataclass(frozen=True)
class Artifact:
    """A rigid reference artifact: calibrated sphere centres in its own frame.

    Parameters
    ----------
    name : str
        What the errors and reports call it (a file's ``name``, else its stem).
    centres : (N, 3) float array, m
        Calibrated coordinates of the sphere centres in the artifact frame.
    uncertainty : float, m
        Standard uncertainty of each calibrated coordinate (independent, isotropic).
    kind : str
        ``'ball_plate'`` (planar) or ``'space_frame'`` (3-D), informational.
    description : str
        Free text (the certificate, say); not compared.
    """

    name: str
    centres: FloatArray
    uncertainty: float = 0.0
    kind: str = 'ball_plate'
    description: str = field(default='', compare=False)

    def __post_init__(self) -> None:
        c = _finite_array(f'artifact {self.name!r} centres', self.centres, (3,))
        if c.shape[0] < 3:
            raise ArtifactError(f'artifact {self.name!r} needs >= 3 spheres, got {c.shape[0]}')
        centred = c - c.mean(axis=0)
        if np.linalg.matrix_rank(centred, tol=1e-9) < 2:
            raise ArtifactError(f'artifact {self.name!r}: sphere centres are collinear')
        u = float(self.uncertainty)
        if not (math.isfinite(u) and u >= 0.0):
            raise ArtifactError(
                f'artifact {self.name!r} uncertainty must be finite and >= 0 m, got {u!r}')
        c.setflags(write=False)
        object.__setattr__(self, 'centres', c)
        object.__setattr__(self, 'uncertainty', u)

    @property
    def n_spheres(self) -> int:
        return int(self.centres.shape[0])

    @property
    def extent(self) -> float:
        """Largest distance of a centre from the centroid, m (lever arm for rotations)."""
        return float(np.linalg.norm(self.centres - self.centres.mean(axis=0), axis=1).max())

    def distances(self) -> FloatArray:
        """(N, N) calibrated centre-to-centre distances, m."""
        d = self.centres[:, None, :] - self.centres[None, :, :]
        return np.asarray(np.linalg.norm(d, axis=2))

    def realise(self, rng: np.random.Generator) -> FloatArray:
        """A physical artifact: calibrated centres plus errors drawn from the uncertainty.

        Returns
        -------
        (N, 3) float array, m
            True centres, ``centres + N(0, uncertainty^2)`` per coordinate.
        """
        return np.asarray(self.centres + rng.standard_normal(self.centres.shape)
                          * self.uncertainty)

    def to_dict(self) -> dict[str, Any]:
        return {'artifact': {
            'name': self.name, 'kind': self.kind, 'description': self.description,
            'uncertainty': float(self.uncertainty),
            'centres': [[float(v) for v in row] for row in self.centres]}}

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.to_dict(), sort_keys=False, default_flow_style=None)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, source: str = '<dict>') -> Artifact:
        body = data.get('artifact') if isinstance(data, Mapping) else None
        if not isinstance(body, Mapping):
            raise ArtifactError(f'{source}: expected a top-level "artifact:" mapping')
        unknown = set(body) - {'name', 'kind', 'description', 'uncertainty', 'centres'}
        if unknown:
            raise ArtifactError(f'{source}: unknown artifact key(s) {sorted(unknown)}')
        if 'centres' not in body:
            raise ArtifactError(f'{source}: artifact has no "centres"')
        try:
            return cls(name=str(body.get('name', Path(source).stem)),
                       centres=body['centres'], uncertainty=body.get('uncertainty', 0.0),
                       kind=str(body.get('kind', 'ball_plate')),
                       description=str(body.get('description', '')))
        except ArtifactError as exc:
            raise ArtifactError(f'{source}: {exc}') from exc


def load_artifact(path: str | Path) -> Artifact:
    """Read an artifact YAML file (format in the module docstring)."""
    path = Path(path)
    doc = read_yaml(path, 'artifact file', ArtifactError)
    return Artifact.from_dict(doc or {}, source=str(path))


def ball_plate(nx: int, ny: int, pitch: float, *, uncertainty: float = 0.0,
               name: str | None = None, rng: np.random.Generator | None = None,
               manufacturing: float = 0.0) -> Artifact:
    """A planar ball plate: an ``nx`` x ``ny`` grid in the artifact's xy-plane, centred.

    Parameters
    ----------
    nx, ny : int >= 2
    pitch : float, m
    uncertainty : float, m
        Calibration standard uncertainty per coordinate.
    rng, manufacturing : optional
        With ``manufacturing > 0`` m, the calibrated in-plane coordinates deviate from
        the ideal grid by uniform +-manufacturing (a real plate is not a perfect grid;
        the calibrated values are what counts).
    """
    if nx < 2 or ny < 2:
        raise ArtifactError(f'ball plate needs nx, ny >= 2, got {nx} x {ny}')
    if not (math.isfinite(pitch) and pitch > 0):
        raise ArtifactError(f'ball plate pitch must be > 0 m, got {pitch!r}')
    gx, gy = np.meshgrid((np.arange(nx) - (nx - 1) / 2) * pitch,
                         (np.arange(ny) - (ny - 1) / 2) * pitch, indexing='xy')
    c = np.stack([gx.ravel(), gy.ravel(), np.zeros(nx * ny)], axis=1)
    if manufacturing > 0:
        if rng is None:
            raise ArtifactError('ball_plate: manufacturing deviations need an rng')
        c[:, :2] += rng.uniform(-manufacturing, manufacturing, (nx * ny, 2))
    return Artifact(name or f'ball_plate_{nx}x{ny}_{pitch * 1e3:g}mm', c, uncertainty,
                    'ball_plate')


# ------------------------------------------------------------------------ poses
@dataclass(frozen=True)
class Pose:
    """Pose of an artifact in ``cmm_frame``: ``X = R c + t``.

    Parameters
    ----------
    rotvec : (3,) float, rad
    translation : (3,) float, m
    """

    rotvec: tuple[float, float, float] = (0.0, 0.0, 0.0)
    translation: tuple[float, float, float] = (0.0, 0.0, 0.4)

    @property
    def R(self) -> FloatArray:  # noqa: N802 - the conventional symbol
        return rotation_matrix(np.asarray(self.rotvec))

    def apply(self, centres: Any) -> FloatArray:
        """(N, 3) positions in ``cmm_frame`` of artifact-frame points (N, 3), m."""
        c = np.asarray(centres, dtype=float)
        return np.asarray(c @ self.R.T + np.asarray(self.translation))

    def perturbed(self, rng: np.random.Generator, shift: float, angle: float) -> Pose:
        """The same pose misplaced by uniform +-shift (m) and +-angle (rad) per axis."""
        r = self.R @ rotation_matrix(rng.uniform(-angle, angle, 3))
        t = np.asarray(self.translation) + rng.uniform(-shift, shift, 3)
        rv = rotation_vector(r)
        return Pose((float(rv[0]), float(rv[1]), float(rv[2])),
                    (float(t[0]), float(t[1]), float(t[2])))


def standard_plate_poses(centre_z: float = 0.400, half_height: float = 0.035) -> list[Pose]:
    """Five plate placements filling the 100 mm envelope centred at (0, 0, ``centre_z``).

    Horizontal near the bottom and the top of the envelope (the top one turned by
    90 deg about z), vertical in the xz- and yz-planes through the axis, and one
    tilted by 45 deg about the y axis (mixes x and z).
    """
    half = math.pi / 2
    return [
        Pose((0.0, 0.0, 0.0), (0.0, 0.0, centre_z - half_height)),
        Pose((0.0, 0.0, half), (0.0, 0.0, centre_z + half_height)),
        Pose((half, 0.0, 0.0), (0.0, 0.0, centre_z)),
        Pose((0.0, half, 0.0), (0.0, 0.0, centre_z)),
        Pose((0.0, math.pi / 4, 0.0), (0.0, 0.0, centre_z)),
    ]


# ------------------------------------------------------------------------- plans
@dataclass(frozen=True)
class Plan:
    """A probing plan: targets in ``cmm_frame`` with dwell times and labels.

    Parameters
    ----------
    points : (M, 3) float array, m
    dwell : (M,) float array, s (> 0)
    pose_index, sphere_index : (M,) int arrays
        Which artifact placement and which sphere each target probes (-1: not a
        probing target, e.g. a transit point).
    name : str
    artifact : str
        Artifact file, relative to the plan file (informational for the session).
    """

    points: FloatArray
    dwell: FloatArray
    pose_index: IntArray
    sphere_index: IntArray
    name: str = 'plan'
    artifact: str = ''
    meta: Mapping[str, Any] = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        p = _finite_array(f'plan {self.name!r} points', self.points, (3,))
        d = np.asarray(self.dwell, dtype=float).reshape(-1)
        if d.shape != (p.shape[0],) or not np.all(np.isfinite(d)) or np.any(d <= 0):
            raise ArtifactError(f'plan {self.name!r}: dwell must be {p.shape[0]} finite '
                                f'values > 0 s, got {d.tolist()[:5]}...')
        pi = np.asarray(self.pose_index, dtype=np.intp).reshape(-1)
        si = np.asarray(self.sphere_index, dtype=np.intp).reshape(-1)
        if pi.shape != d.shape or si.shape != d.shape:
            raise ArtifactError(f'plan {self.name!r}: pose/sphere labels must have '
                                f'{d.size} entries')
        object.__setattr__(self, 'points', p)
        object.__setattr__(self, 'dwell', d)
        object.__setattr__(self, 'pose_index', pi)
        object.__setattr__(self, 'sphere_index', si)

    def to_yaml(self) -> str:
        """The plan file (top-level ``targets`` list, as ``cmm session --plan`` reads)."""
        targets = [{'name': target_name(int(pk), int(sj)), 'point': [float(v) for v in pt],
                    'dwell': float(dw)}
                   for pt, dw, pk, sj in zip(self.points, self.dwell, self.pose_index,
                                             self.sphere_index, strict=True)]
        body: dict[str, Any] = {'name': self.name, 'frame': 'cmm_frame',
                                'artifact': self.artifact}
        body.update(dict(self.meta))
        body['targets'] = targets
        return yaml.safe_dump(body, sort_keys=False, default_flow_style=None, width=200)


_LABEL = re.compile(r'^pose(\d+)/sphere(\d+)$')


def target_name(pose: int, sphere: int) -> str:
    """Name of a probing target: ``pose<k>/sphere<jj>``."""
    return f'pose{pose}/sphere{sphere:02d}'


def parse_target_name(name: str) -> tuple[int, int]:
    """(pose, sphere) of a probing target's name, or (-1, -1) for any other name."""
    m = _LABEL.match(str(name))
    return (int(m.group(1)), int(m.group(2))) if m else (-1, -1)


def plan_from_targets(targets: Sequence[Mapping[str, Any]], *, name: str = 'plan',
                      artifact: str = '', meta: Mapping[str, Any] | None = None,
                      default_dwell: float = 0.5, source: str = 'plan') -> Plan:
    """A :class:`Plan` from target mappings ``{point, dwell, name}`` (file or bag metadata)."""
    pts, dw, pk, sj = [], [], [], []
    for i, tgt in enumerate(targets):
        if not isinstance(tgt, Mapping) or 'point' not in tgt:
            raise ArtifactError(f'{source}: target {i} must be a mapping with "point"')
        pts.append(tgt['point'])
        dw.append(tgt.get('dwell', default_dwell))
        k, j = parse_target_name(str(tgt.get('name', '')))
        pk.append(k)
        sj.append(j)
    if not pts:
        raise ArtifactError(f'{source}: the plan has no targets')
    try:
        return Plan(np.asarray(pts, dtype=float), np.asarray(dw, dtype=float),
                    np.asarray(pk), np.asarray(sj), name, artifact, dict(meta or {}))
    except (ArtifactError, ValueError, TypeError) as exc:
        raise ArtifactError(f'{source}: {exc}') from exc


def make_plan(artifact: Artifact, poses: Sequence[Pose], *, dwell: float = 0.3,
              true_centres: Any | None = None, name: str = 'plan',
              artifact_file: str = '', meta: Mapping[str, Any] | None = None) -> Plan:
    """Targets that probe every sphere of ``artifact`` in each of ``poses``.

    Parameters
    ----------
    artifact : Artifact
    poses : sequence of Pose
        Physical placements (what the machine really sees; unknown to the fit).
    dwell : float, s
    true_centres : (N, 3) array_like, m, optional
        The physical sphere centres in the artifact frame (default: the calibrated
        ones); see :meth:`Artifact.realise`.
    """
    c = artifact.centres if true_centres is None else np.asarray(true_centres, dtype=float)
    if c.shape != artifact.centres.shape:
        raise ArtifactError(f'true_centres must have shape {artifact.centres.shape}, '
                            f'got {c.shape}')
    if not poses:
        raise ArtifactError('make_plan needs at least one pose')
    pts = np.concatenate([pose.apply(c) for pose in poses])
    n = artifact.n_spheres
    pose_idx = np.repeat(np.arange(len(poses)), n)
    sphere_idx = np.tile(np.arange(n), len(poses))
    return Plan(pts, np.full(pts.shape[0], float(dwell)), pose_idx, sphere_idx, name,
                artifact_file, dict(meta or {}))


def load_plan(path: str | Path) -> Plan:
    """Read a plan YAML file (format in the module docstring; a bare list also works)."""
    path = Path(path)
    doc = read_yaml(path, 'plan file', ArtifactError)
    body: Mapping[str, Any] = doc if isinstance(doc, Mapping) else {'targets': doc}
    if not isinstance(body.get('targets'), list):
        raise ArtifactError(f'{path}: expected a "targets:" list')
    meta = {k: v for k, v in body.items() if k not in ('name', 'artifact', 'targets')}
    return plan_from_targets(body['targets'], name=str(body.get('name', path.stem)),
                             artifact=str(body.get('artifact', '')), meta=meta,
                             source=str(path))
