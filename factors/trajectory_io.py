"""Planar trajectory files: TUM, KITTI and CSV, read and written by pure functions.

A planar trajectory is ``times`` (K,) in seconds and ``poses`` (K, 3) ``(x m, y m, yaw rad)``,
the yaw a rotation about z, counter-clockwise from x, in a right-handed x-y plane (the
library's N or W frame, whichever the poses are in). The formats:

``tum`` (``.tum``; TUM RGB-D / evo)
    one pose per line, ``t x y z qx qy qz qw`` separated by spaces; written with ``z = 0`` and
    the quaternion of the yaw about z (``qx = qy = 0, qz = sin(yaw/2), qw = cos(yaw/2)``).
    Lines starting with ``#`` and blank lines are ignored. Reading a 3-D file keeps ``x, y``
    and the yaw of the quaternion (``atan2(2(qw qz + qx qy), qw² + qx² - qy² - qz²)``), so roll
    and pitch are dropped.
``kitti`` (``.kitti``; KITTI odometry poses)
    one pose per line, 12 numbers: the 3x4 matrix ``[R | t]`` row by row. Written as
    ``R = Rz(yaw)``, ``t = (x, y, 0)``; read back as ``x = t[0]``, ``y = t[1]``,
    ``yaw = atan2(R[1,0], R[0,0])``. This is the planar convention of this library, not the
    KITTI camera frame (x right, y down, z forward, the ground in x-z): convert KITTI ground
    truth before reading it as planar poses. KITTI pose files hold no times: they come from
    a separate times file (one time in seconds per line, KITTI's ``times.txt``) or are
    ``None``.
``csv`` (``.csv``)
    a header line then one pose per line: ``t,x,y,yaw`` (``phi`` is accepted for ``yaw``), and
    optionally the pose covariance's upper triangle ``cov_xx,cov_xy,cov_xyaw,cov_yy,cov_yyaw,
    cov_yawyaw`` (m², m·rad, rad²; axes of the poses' frame). Column order is free.

Yaws read from TUM and KITTI are wrapped to (-pi, pi]; CSV keeps them as written. Writers write
every number in full precision (Python's shortest round-trip form), so a written trajectory
reads back unchanged (to 1e-15; yaw modulo 2 pi for TUM and KITTI). ``.txt`` files are TUM or
KITTI by their first data line (8 or 12 numbers). Malformed rows raise :class:`ValueError`
naming the file and the line.

Usage::

    from singlelink.factors import trajectory_io as tio

    traj = tio.read_trajectory("vo.tum")             # Trajectory(times, poses, covariances)
    tio.write_trajectory("world.kitti", traj.times, traj.poses)
    tio.write_tum(sys.stdout, traj.times, traj.poses, header="world frame")
"""

from __future__ import annotations

import csv
import io
import math
import os
from collections.abc import Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Literal, NamedTuple, get_args

import numpy as np
from numpy.typing import ArrayLike

__all__ = [
    "CSV_COVARIANCE_COLUMNS",
    "Trajectory",
    "TrajectoryFormat",
    "format_tum",
    "read_csv",
    "read_kitti",
    "read_times",
    "read_trajectory",
    "read_tum",
    "trajectory_format",
    "write_csv",
    "write_kitti",
    "write_times",
    "write_trajectory",
    "write_tum",
    "yaw_from_quaternion",
]

TrajectoryFormat = Literal["tum", "kitti", "csv"]
FORMATS: tuple[str, ...] = get_args(TrajectoryFormat)
EXTENSIONS: dict[str, TrajectoryFormat] = {".tum": "tum", ".kitti": "kitti", ".csv": "csv"}
#: CSV covariance columns: the upper triangle of the (3, 3) covariance of ``(x, y, yaw)``
CSV_COVARIANCE_COLUMNS = ("cov_xx", "cov_xy", "cov_xyaw", "cov_yy", "cov_yyaw", "cov_yawyaw")
_UPPER = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))

PathOrStream = str | os.PathLike[str] | IO[str]


class Trajectory(NamedTuple):
    """A planar trajectory read from a file.

    Attributes:
        times: (K,) seconds, or ``None`` (a KITTI file without a times file).
        poses: (K, 3) ``(x m, y m, yaw rad)``.
        covariances: (K, 3, 3) of ``(x, y, yaw)`` (m², m·rad, rad²), or ``None`` (only CSV files
            with covariance columns have them; NaN where a row leaves them empty).
    """

    times: np.ndarray | None
    poses: np.ndarray
    covariances: np.ndarray | None = None


def _name(source: PathOrStream) -> str:
    if isinstance(source, str | os.PathLike):
        return os.fspath(source)
    return str(getattr(source, "name", "<stream>"))


@contextmanager
def _opened(target: PathOrStream, mode: str) -> Iterator[IO[str]]:
    if isinstance(target, str | os.PathLike):
        with open(target, mode, encoding="utf-8", newline="" if "w" in mode else None) as fh:
            yield fh
    else:
        yield target


def _num(v: float) -> str:
    """Full-precision text of a float (shortest form that reads back exactly)."""
    return repr(float(v))


def _data_lines(source: PathOrStream) -> Iterator[tuple[int, str]]:
    """(1-based line number, stripped text) of the lines that are not blank or ``#`` comments."""
    with _opened(source, "r") as fh:
        for n, line in enumerate(fh, 1):
            text = line.strip()
            if text and not text.startswith("#"):
                yield n, text


def _floats(name: str, n: int, fields: Sequence[str], count: int, what: str) -> list[float]:
    if len(fields) != count:
        raise ValueError(f"{name}, line {n}: expected {count} numbers ({what}), got {len(fields)}")
    try:
        values = [float(v) for v in fields]
    except ValueError:
        raise ValueError(f"{name}, line {n}: not a number in {' '.join(fields)!r}") from None
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{name}, line {n}: not a finite number in {' '.join(fields)!r}")
    return values


def _checked(times: ArrayLike | None, poses: ArrayLike) -> tuple[np.ndarray | None, np.ndarray]:
    p = np.asarray(poses, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"poses must be (K, 3) (x, y, yaw), got shape {p.shape}")
    t = None
    if times is not None:
        t = np.asarray(times, dtype=float)
        if t.shape != (len(p),):
            raise ValueError(f"times must be ({len(p)},) like the poses, got shape {t.shape}")
        bad = np.flatnonzero(~np.isfinite(t))
        if bad.size:
            raise ValueError(f"time {bad[0]} is not finite ({t[bad[0]]})")
    bad = np.flatnonzero(~np.isfinite(p).all(axis=1))
    if bad.size:
        raise ValueError(f"pose {bad[0]} is not finite ({p[bad[0]].tolist()})")
    return t, p


def _wrap(a: float) -> float:
    """An angle in (-pi, pi]."""
    w = math.atan2(math.sin(a), math.cos(a))
    return math.pi if w == -math.pi else w


def yaw_from_quaternion(qx: float, qy: float, qz: float, qw: float) -> float:
    """The yaw (rad, about z, in (-pi, pi]) of a rotation quaternion (need not be unit).

    Raises:
        ValueError: a zero quaternion.
    """
    siny = 2.0 * (qw * qz + qx * qy)
    cosy = qw * qw + qx * qx - qy * qy - qz * qz
    if qx == qy == qz == qw == 0.0:
        raise ValueError("zero quaternion")
    yaw = math.atan2(siny, cosy)
    return math.pi if yaw == -math.pi else yaw


def _stack(times: list[float], poses: list[list[float]]) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(times, dtype=float), np.asarray(poses, dtype=float).reshape(-1, 3)


# --- TUM ------------------------------------------------------------------------------------


def read_tum(source: PathOrStream) -> Trajectory:
    """Read a TUM trajectory ``t x y z qx qy qz qw``: times (K,) s and poses (K, 3).

    ``z`` and the quaternion's roll and pitch are dropped (the yaw is the quaternion's, see
    :func:`yaw_from_quaternion`); ``#`` comments and blank lines are skipped.

    Raises:
        ValueError: a line without 8 finite numbers, or a zero quaternion (naming file and line).
    """
    name = _name(source)
    times: list[float] = []
    poses: list[list[float]] = []
    for n, text in _data_lines(source):
        t, x, y, _z, qx, qy, qz, qw = _floats(name, n, text.split(), 8, "t x y z qx qy qz qw")
        try:
            yaw = yaw_from_quaternion(qx, qy, qz, qw)
        except ValueError as exc:
            raise ValueError(f"{name}, line {n}: {exc}") from None
        times.append(t)
        poses.append([x, y, yaw])
    t_arr, p_arr = _stack(times, poses)
    return Trajectory(t_arr, p_arr)


def _tum_lines(times: np.ndarray, poses: np.ndarray) -> Iterator[str]:
    for t, (x, y, yaw) in zip(times, poses, strict=True):
        qz, qw = math.sin(yaw / 2.0), math.cos(yaw / 2.0)
        yield f"{_num(t)} {_num(x)} {_num(y)} 0.0 0.0 0.0 {_num(qz)} {_num(qw)}\n"


def format_tum(times: ArrayLike, poses: ArrayLike) -> str:
    """TUM text (one ``t x y 0 0 0 qz qw`` line per pose, newline-terminated) of ``times`` (K,)
    s and planar ``poses`` (K, 3) ``(x m, y m, yaw rad)``.

    Raises:
        ValueError: shapes that do not match, or a non-finite time or pose (naming its index).
    """
    t, p = _checked(times, poses)
    assert t is not None
    return "".join(_tum_lines(t, p))


def _header_lines(header: str | Iterable[str] | None) -> str:
    if header is None:
        return ""
    lines = header.splitlines() if isinstance(header, str) else list(header)
    return "".join(f"# {ln}\n" for ln in lines)


def write_tum(
    target: PathOrStream, times: ArrayLike, poses: ArrayLike, *, header: str | None = None
) -> int:
    """Write a TUM trajectory (see :func:`format_tum`) to a path or a text stream.

    Args:
        target: file path (overwritten) or an open text stream (appended to, left open).
        times: (K,) seconds.
        poses: (K, 3) ``(x m, y m, yaw rad)``.
        header: comment text written first, each of its lines as ``# line``.

    Returns:
        K, the number of poses written.
    """
    text = format_tum(times, poses)
    with _opened(target, "w") as fh:
        fh.write(_header_lines(header) + text)
    return len(np.asarray(poses).reshape(-1, 3))


# --- KITTI ----------------------------------------------------------------------------------


def read_times(source: PathOrStream) -> np.ndarray:
    """Read a times file (KITTI ``times.txt``): the first number of each line, seconds (K,).

    Raises:
        ValueError: a line that does not start with a finite number (naming file and line).
    """
    name = _name(source)
    out: list[float] = []
    for n, text in _data_lines(source):
        out.append(_floats(name, n, text.split()[:1], 1, "t")[0])
    return np.asarray(out, dtype=float)


def write_times(target: PathOrStream, times: ArrayLike) -> int:
    """Write one time (seconds) per line; returns the number written."""
    t = np.asarray(times, dtype=float).reshape(-1)
    with _opened(target, "w") as fh:
        fh.write("".join(_num(v) + "\n" for v in t))
    return len(t)


def read_kitti(source: PathOrStream, times: PathOrStream | None = None) -> Trajectory:
    """Read KITTI poses (12 numbers a line, ``[R | t]`` row-major) as planar poses (K, 3).

    ``x, y`` are ``t[0], t[1]`` and the yaw ``atan2(R[1,0], R[0,0])``: the rotation is taken
    to be about z (see the module docstring for the convention).

    Args:
        source: the pose file.
        times: an optional times file (one time in seconds per line, as many as poses).

    Returns:
        :class:`Trajectory` whose ``times`` are ``None`` without a times file.

    Raises:
        ValueError: a line without 12 finite numbers, or a times file of another length.
    """
    name = _name(source)
    poses: list[list[float]] = []
    for n, text in _data_lines(source):
        m = _floats(name, n, text.split(), 12, "r11 r12 r13 tx r21 r22 r23 ty r31 r32 r33 tz")
        poses.append([m[3], m[7], _wrap(math.atan2(m[4], m[0]))])
    p = np.asarray(poses, dtype=float).reshape(-1, 3)
    t = None
    if times is not None:
        t = read_times(times)
        if len(t) != len(p):
            raise ValueError(f"{_name(times)} has {len(t)} times for {len(p)} poses in {name}")
    return Trajectory(t, p)


def write_kitti(
    target: PathOrStream,
    poses: ArrayLike,
    *,
    times: ArrayLike | None = None,
    times_target: PathOrStream | None = None,
) -> int:
    """Write planar poses (K, 3) as KITTI lines ``[Rz(yaw) | (x, y, 0)]`` (12 numbers).

    Args:
        target: file path (overwritten) or open text stream.
        poses: (K, 3) ``(x m, y m, yaw rad)``.
        times: (K,) seconds, written to ``times_target`` when both are given.
        times_target: where the times go (a KITTI pose file has none).

    Returns:
        K.
    """
    t, p = _checked(times, poses)
    lines = []
    for x, y, yaw in p:
        c, s = math.cos(yaw), math.sin(yaw)
        row = (c, -s, 0.0, x, s, c, 0.0, y, 0.0, 0.0, 1.0, 0.0)
        lines.append(" ".join(_num(v) for v in row) + "\n")
    with _opened(target, "w") as fh:
        fh.write("".join(lines))
    if t is not None and times_target is not None:
        write_times(times_target, t)
    return len(p)


# --- CSV ------------------------------------------------------------------------------------


def csv_table(
    source: PathOrStream, required: Sequence[str], aliases: Mapping[str, str] | None = None
) -> tuple[dict[str, int], list[tuple[int, list[str]]], int]:
    """A CSV file with a header (blank lines and ``#`` comments skipped): ``(column -> index,
    [(line number, stripped fields)], header line number)``. ``aliases`` maps a required column
    to another name it may have (``{"yaw": "phi"}``). One reader for every CSV file we take.

    Raises:
        ValueError: an empty file, a required column missing, or a row of another length than
            the header (naming file and line).
    """
    name = _name(source)
    with _opened(source, "r") as fh:
        lines = [(n, ln) for n, ln in enumerate(fh, 1) if ln.strip() and not ln.startswith("#")]
    if not lines:
        raise ValueError(f"{name}: empty, expected a header {','.join(required)}")
    rows = list(csv.reader(ln for _, ln in lines))
    header = [h.strip().lower() for h in rows[0]]
    col = {h: i for i, h in enumerate(header)}
    for want, other in (aliases or {}).items():
        if want not in col and other in col:
            col[want] = col[other]
    missing = [c for c in required if c not in col]
    if missing:
        raise ValueError(
            f"{name}, line {lines[0][0]}: header {','.join(header)!r} lacks {', '.join(missing)}"
        )
    body = []
    for (n, _), row in zip(lines[1:], rows[1:], strict=True):
        if len(row) != len(header):
            raise ValueError(f"{name}, line {n}: {len(row)} fields for {len(header)} columns")
        body.append((n, [v.strip() for v in row]))
    return col, body, lines[0][0]


def read_csv(source: PathOrStream) -> Trajectory:
    """Read a CSV trajectory with a header ``t,x,y,yaw`` (or ``phi``) and optional covariance
    columns :data:`CSV_COVARIANCE_COLUMNS` (all six or none; empty cells are NaN).

    Raises:
        ValueError: a missing column, or a row with a missing or non-numeric value (naming file
            and line).
    """
    name = _name(source)
    col, body, header_line = csv_table(source, ("t", "x", "y", "yaw"), aliases={"yaw": "phi"})
    cov_cols = [c for c in CSV_COVARIANCE_COLUMNS if c in col]
    if cov_cols and len(cov_cols) != len(CSV_COVARIANCE_COLUMNS):
        lack = [c for c in CSV_COVARIANCE_COLUMNS if c not in col]
        raise ValueError(f"{name}, line {header_line}: covariance columns lack {', '.join(lack)}")
    times: list[float] = []
    poses: list[list[float]] = []
    covs: list[list[float]] = []
    for n, row in body:
        fields = [row[col[c]] for c in ("t", "x", "y", "yaw")]
        t, x, y, yaw = _floats(name, n, fields, 4, "t,x,y,yaw")
        times.append(t)
        poses.append([x, y, yaw])
        if cov_cols:
            try:
                covs.append([float(row[col[c]]) if row[col[c]] else math.nan
                             for c in CSV_COVARIANCE_COLUMNS])  # fmt: skip
            except ValueError:
                raise ValueError(f"{name}, line {n}: a covariance is not a number") from None
    t_arr, p_arr = _stack(times, poses)
    cov = None
    if cov_cols:
        cov = np.empty((len(covs), 3, 3))
        for j, (a, b) in enumerate(_UPPER):
            cov[:, a, b] = cov[:, b, a] = np.asarray(covs, dtype=float).reshape(-1, 6)[:, j]
    return Trajectory(t_arr, p_arr, cov)


def write_csv(
    target: PathOrStream,
    times: ArrayLike,
    poses: ArrayLike,
    covariances: ArrayLike | None = None,
) -> int:
    """Write a CSV trajectory ``t,x,y,yaw`` (plus the covariance columns when given).

    Args:
        target: file path (overwritten) or open text stream.
        times: (K,) seconds.
        poses: (K, 3) ``(x m, y m, yaw rad)``.
        covariances: optional (K, 3, 3) of ``(x, y, yaw)``; its upper triangle is written
            (NaN as ``nan``).

    Returns:
        K.
    """
    t, p = _checked(times, poses)
    assert t is not None
    cov = None
    if covariances is not None:
        cov = np.asarray(covariances, dtype=float)
        if cov.shape != (len(p), 3, 3):
            raise ValueError(f"covariances must be ({len(p)}, 3, 3), got shape {cov.shape}")
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["t", "x", "y", "yaw", *(CSV_COVARIANCE_COLUMNS if cov is not None else ())])
    for k in range(len(p)):
        extra = [_num(cov[k, a, b]) for a, b in _UPPER] if cov is not None else []
        w.writerow([_num(t[k]), *(_num(v) for v in p[k]), *extra])
    with _opened(target, "w") as fh:
        fh.write(buf.getvalue())
    return len(p)


# --- any format -----------------------------------------------------------------------------


def _sniff(path: Path) -> TrajectoryFormat:
    """TUM or KITTI from the number of fields on the first data line of a ``.txt`` file."""
    for n, text in _data_lines(path):
        count = len(text.split())
        if count == 8:
            return "tum"
        if count == 12:
            return "kitti"
        raise ValueError(
            f"{path}, line {n}: {count} numbers, neither TUM (8) nor KITTI (12); give the format"
        )
    raise ValueError(f"{path}: no poses, cannot tell TUM from KITTI; give the format")


def trajectory_format(
    path: str | os.PathLike[str], fmt: str | None = None, *, reading: bool = True
) -> TrajectoryFormat:
    """The format of a trajectory file: ``fmt`` if given, else from the extension (``.tum``,
    ``.kitti``, ``.csv``; a ``.txt`` file being read is TUM or KITTI by its first data line).

    Raises:
        ValueError: an unknown ``fmt`` or extension (or a ``.txt`` file to write).
    """
    if fmt is not None:
        if fmt not in FORMATS:
            raise ValueError(f"unknown trajectory format {fmt!r} (one of {', '.join(FORMATS)})")
        return fmt  # type: ignore[return-value]
    p = Path(path)
    ext = p.suffix.lower()
    if ext in EXTENSIONS:
        return EXTENSIONS[ext]
    if ext == ".txt" and reading:
        return _sniff(p)
    raise ValueError(
        f"cannot tell the trajectory format of {p.name} from its extension "
        f"(.tum, .kitti, .csv{', .txt' if reading else ''}); give the format"
    )


def read_trajectory(
    path: str | os.PathLike[str],
    fmt: str | None = None,
    *,
    times: str | os.PathLike[str] | None = None,
) -> Trajectory:
    """Read a planar trajectory in any of the formats (:func:`trajectory_format` picks it).

    Args:
        path: the file.
        fmt: ``tum``, ``kitti`` or ``csv``; ``None``: from the extension.
        times: KITTI only: a times file (one time in seconds per line).
    """
    kind = trajectory_format(path, fmt)
    if kind == "tum":
        return read_tum(path)
    if kind == "kitti":
        return read_kitti(path, times)
    return read_csv(path)


def write_trajectory(
    path: str | os.PathLike[str],
    times: ArrayLike,
    poses: ArrayLike,
    fmt: str | None = None,
    *,
    covariances: ArrayLike | None = None,
    times_path: str | os.PathLike[str] | None = None,
) -> TrajectoryFormat:
    """Write a planar trajectory in the format of ``fmt`` or of the extension.

    Args:
        path: the file (overwritten).
        times: (K,) seconds (KITTI: written to ``times_path`` if given, else not written).
        poses: (K, 3) ``(x m, y m, yaw rad)``.
        fmt: ``tum``, ``kitti`` or ``csv``; ``None``: from the extension.
        covariances: (K, 3, 3), written by CSV only.
        times_path: KITTI only: where to write the times.

    Returns:
        The format written.
    """
    kind = trajectory_format(path, fmt, reading=False)
    if kind == "tum":
        write_tum(path, times, poses)
    elif kind == "kitti":
        write_kitti(path, poses, times=times, times_target=times_path)
    else:
        write_csv(path, times, poses, covariances)
    return kind
