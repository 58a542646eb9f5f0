"""The small recorded set shipped in tests/data (regenerate: ``firmware-sim make-test-data tests/data``)."""
from __future__ import annotations

from pathlib import Path

from .sim import simulate, write_log, write_truth_csv

_LC = {"ay_peak": 6.0, "settle_s": 1.0}
#: file stem -> (scenario, simulate kwargs); default vehicle, seed = position in this table. Kept small (a
#: candump -L log costs ~40 kB per second of driving): other speeds are one simulate() call away.
DATASETS: dict[str, tuple[str, dict]] = {
    "lane_change_60": ("lane_change", {"speed_kmh": 60.0, **_LC}),
    "lane_change_90": ("lane_change", {"speed_kmh": 90.0, **_LC}),
    "lane_change_150": ("lane_change", {"speed_kmh": 150.0, **_LC}),
    "lane_change_90_ay8": ("lane_change", {"speed_kmh": 90.0, **_LC, "ay_peak": 8.0}),
    "lane_change_90_straight5": ("lane_change", {"speed_kmh": 90.0, **_LC, "pre_straight_s": 5.0,
                                                 "kind": "single"}),
    "road_change_90": ("road_change", {"speed_kmh": 90.0, "sequence": "dry,wet", "pause_s": 2.0,
                                       "settle_s": 1.0}),
}


def make_test_data(directory: str | Path, names: list[str] | None = None, echo=print) -> list[Path]:
    """Regenerate the shipped logs and truth CSVs into ``directory``; returns the written paths."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for k, (stem, (scenario, kwargs)) in enumerate(DATASETS.items()):
        if names and stem not in names:
            continue
        result = simulate(scenario, seed=k, **kwargs)
        log, csv = out / f"{stem}.log", out / f"{stem}.truth.csv"
        write_log(log, result.frames)
        write_truth_csv(csv, result.truth)
        written += [log, csv]
        echo(f"{stem}: {scenario} {kwargs} seed={k}: {len(result.frames)} frames, {result.duration_s:.1f} s")
    return written
