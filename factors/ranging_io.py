"""Single-link range logs and station coordinates: CSV (and YAML for stations) files.

Ranges CSV
    a header then one range a line: ``t,station_id,range_m`` and optionally ``sigma_m``
    (t in seconds on the VO keyframes' clock, range and its 1-sigma in metres). Column order is
    free; ``#`` lines and blank lines are skipped. Read as the ``(t, station_id, range_m[,
    sigma_m])`` rows that :func:`singlelink.factors.solve_session` takes (an empty ``sigma_m``
    cell: the solver's default for that row).
Stations CSV
    ``station_id,x,y`` (world coordinates W, metres); other columns are ignored.
Stations YAML (``.yaml``/``.yml``)
    either a mapping ``{station_id: [x, y]}`` (or ``{station_id: {x: .., y: ..}}``), or a list
    ``[{station_id: .., x: .., y: ..}, ...]``, optionally under a top-level ``stations:`` key.

Station ids are read as strings (``17`` in a file is the id ``"17"``), in ranges and stations
files alike, so that the two match.

Usage::

    from singlelink.factors import ranging_io

    rows = ranging_io.read_ranges("ranges.csv")        # [(t, "A", 12.3), ...]
    stations = ranging_io.read_stations("stations.csv")  # {"A": (x, y), ...}
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml

from singlelink.factors.trajectory_io import csv_table

__all__ = ["RangeRow", "read_ranges", "read_stations", "write_ranges", "write_stations"]

RangeRow = tuple[float, str, float] | tuple[float, str, float, float]
PathLike = str | os.PathLike[str]


def _number(name: str, n: int, column: str, text: str, *, positive: bool = False) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"{name}, line {n}: {column} {text!r} is not a number") from None
    if not math.isfinite(value) or (positive and value <= 0.0):
        kind = "a positive" if positive else "a finite"
        raise ValueError(f"{name}, line {n}: {column} {text!r} is not {kind} number")
    return value


def read_ranges(path: PathLike) -> list[RangeRow]:
    """Read a ranges CSV (``t,station_id,range_m[,sigma_m]``) as solver rows.

    Returns:
        ``(t s, station_id, range_m)`` rows, or ``(t, station_id, range_m, sigma_m)`` where the
        file has a non-empty ``sigma_m``, in file order.

    Raises:
        ValueError: a missing column, an empty station id, or a time, range or sigma that is not
            a finite number (range, sigma: positive), naming the file and line.
    """
    name = os.fspath(path)
    col, body, _ = csv_table(path, ("t", "station_id", "range_m"))
    out: list[RangeRow] = []
    for n, f in body:
        t = _number(name, n, "t", f[col["t"]])
        sid = f[col["station_id"]]
        if not sid:
            raise ValueError(f"{name}, line {n}: empty station_id")
        r = _number(name, n, "range_m", f[col["range_m"]], positive=True)
        if "sigma_m" in col and f[col["sigma_m"]]:
            out.append((t, sid, r, _number(name, n, "sigma_m", f[col["sigma_m"]], positive=True)))
        else:
            out.append((t, sid, r))
    return out


def write_ranges(path: PathLike, rows: Iterable[Sequence[object]]) -> int:
    """Write ``(t s, station_id, range_m[, sigma_m])`` rows as a ranges CSV (full precision;
    the ``sigma_m`` column only when some row has one). Returns the number of rows."""
    rows = [tuple(r) for r in rows]
    with_sigma = any(len(r) > 3 and r[3] is not None for r in rows)
    with open(path, "w", encoding="utf-8", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(["t", "station_id", "range_m", *(["sigma_m"] if with_sigma else [])])
        for r in rows:
            t, sid, rng = r[:3]
            line = [repr(float(t)), str(sid), repr(float(rng))]  # type: ignore[arg-type]
            if with_sigma:
                sig = r[3] if len(r) > 3 else None
                line.append("" if sig is None else repr(float(sig)))  # type: ignore[arg-type]
            w.writerow(line)
    return len(rows)


def _station(name: str, where: str, sid: Any, value: Any) -> tuple[str, tuple[float, float]]:
    if isinstance(value, Mapping):
        xy = [value.get("x"), value.get("y")]
    elif isinstance(value, Sequence) and not isinstance(value, str):
        xy = list(value)[:2] if len(value) in (2, 3) else []
    else:
        xy = []
    nums = [float(v) for v in xy if isinstance(v, int | float) and not isinstance(v, bool)]
    if len(xy) != 2 or len(nums) != 2:
        raise ValueError(f"{name}: station {sid!r} ({where}): expected x, y numbers, got {value!r}")
    x, y = nums
    if not (math.isfinite(x) and math.isfinite(y)):
        raise ValueError(f"{name}: station {sid!r} ({where}): coordinates not finite")
    return str(sid), (x, y)


def _read_stations_yaml(path: PathLike) -> dict[str, tuple[float, float]]:
    name = os.fspath(path)
    try:
        with open(path, encoding="utf-8") as fh:
            data = yaml.safe_load(fh)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f", line {mark.line + 1}" if mark is not None else ""
        raise ValueError(f"{name}{where}: not valid YAML") from None
    if isinstance(data, Mapping) and "stations" in data:
        data = data["stations"]
    out: dict[str, tuple[float, float]] = {}
    if isinstance(data, Mapping):
        items = [(sid, v, f"key {sid!r}") for sid, v in data.items()]
    elif isinstance(data, list):
        items = []
        for i, v in enumerate(data):
            if not isinstance(v, Mapping) or "station_id" not in v:
                raise ValueError(f"{name}: item {i} is not a mapping with a station_id")
            items.append((v["station_id"], v, f"item {i}"))
    else:
        raise ValueError(f"{name}: expected a mapping or list of stations")
    for sid, v, where in items:
        key, xy = _station(name, where, sid, v)
        if key in out:
            raise ValueError(f"{name}: station {key!r} ({where}) appears twice")
        out[key] = xy
    return out


def read_stations(path: PathLike) -> dict[str, tuple[float, float]]:
    """Read station world coordinates (W, metres): a CSV ``station_id,x,y`` or a YAML file.

    Returns:
        station id (str) → ``(x, y)``.

    Raises:
        ValueError: a missing column, a non-numeric coordinate or a station listed twice,
            naming the file and the line (CSV) or item (YAML).
    """
    if Path(path).suffix.lower() in (".yaml", ".yml"):
        return _read_stations_yaml(path)
    name = os.fspath(path)
    col, body, _ = csv_table(path, ("station_id", "x", "y"))
    out: dict[str, tuple[float, float]] = {}
    for n, f in body:
        sid = f[col["station_id"]]
        if not sid:
            raise ValueError(f"{name}, line {n}: empty station_id")
        if sid in out:
            raise ValueError(f"{name}, line {n}: station {sid!r} appears twice")
        out[sid] = (_number(name, n, "x", f[col["x"]]), _number(name, n, "y", f[col["y"]]))
    return out


def write_stations(path: PathLike, stations: Mapping[Any, Sequence[float]]) -> int:
    """Write station id → ``(x, y)`` (W, metres) as a stations CSV; returns the count."""
    with open(path, "w", encoding="utf-8", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(["station_id", "x", "y"])
        for sid, xy in stations.items():
            w.writerow([str(sid), repr(float(xy[0])), repr(float(xy[1]))])
    return len(stations)
