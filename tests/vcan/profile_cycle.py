"""Where the daemon's cycle time goes on a real vcan0 (run it as root where vcan0 is up, e.g. inside the VM).

``python tests/vcan/profile_cycle.py [--seconds S] [--rate HZ]``: the daemon's loop (``Daemon.run``, on
``CanLink("socketcan", "vcan0")``) while canplayer replays the 90 km/h lane change in a loop; first S seconds without a
profiler (the loop's rate, overruns, CPU per cycle [ms]), then S seconds under cProfile (the functions by own
time, and the cycle's parts by cumulative time). Uses only the public API, so it profiles any checkout
(PYTHONPATH=<checkout>).
"""
from __future__ import annotations

import argparse
import cProfile
import pstats
import subprocess
import time
from pathlib import Path

from estimator import config
from estimator.bus import CanLink
from estimator.codec import load_codec
from estimator.core import Estimator
from estimator.daemon import Daemon
from estimator.sdnotify import Notifier

LOG = Path(__file__).resolve().parents[1] / "data" / "lane_change_90.log"
PARTS = ("cycle", "drain", "drain_frames", "run_cycle", "send", "poll", "handle_message", "queue_frames",
         "recv", "summary", "status")


def _loop(daemon: Daemon, cycles: int, profile: cProfile.Profile | None) -> tuple[float, float]:
    """(wall [s], process CPU [s]) of `cycles` more cycles of the daemon's loop."""
    wall, cpu = time.monotonic(), time.process_time()
    if profile is not None:
        profile.enable()
    daemon.run(max_cycles=daemon.cycles + cycles)
    if profile is not None:
        profile.disable()
    return time.monotonic() - wall, time.process_time() - cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--rate", type=float, default=100.0)
    parser.add_argument("--channel", default="vcan0")
    args = parser.parse_args()
    cfg = config.default().with_values("estimator", rate_hz=args.rate)
    codec = load_codec()
    Estimator(cfg, codec).run_cycle(0.0)
    estimator = Estimator(cfg, codec)
    link = CanLink("socketcan", args.channel, codec.input_ids)
    link.open(required=True)
    daemon = Daemon(cfg, estimator, link, Notifier({}))
    player = subprocess.Popen(["canplayer", "-l", "i", "-I", str(LOG), f"{args.channel}={args.channel}"])
    try:
        daemon.run(max_cycles=int(args.rate))  # settle: the first second of the replay
        cycles = int(args.seconds * args.rate)
        for label, profile in (("without profiler", None), ("under cProfile", cProfile.Profile())):
            accepted, overruns = estimator.status["accepted_frames"], daemon.overruns
            wall, cpu = _loop(daemon, cycles, profile)
            print(f"{label}: {cycles} cycles in {wall:.2f} s = {cycles / wall:.1f} Hz of {args.rate:g}, "
                  f"CPU {1e3 * cpu / cycles:.2f} ms/cycle ({100 * cpu / wall:.0f} %), "
                  f"overruns {daemon.overruns - overruns}, frames accepted "
                  f"{(estimator.status['accepted_frames'] - accepted) / cycles:.1f}/cycle")
        stats = pstats.Stats(profile)
        stats.sort_stats("tottime").print_stats(25)
        print(f"cumulative per cycle [ms] ({cycles} cycles):")
        for (path, line, name), (_calls, _primitive, _own, cumulative, _callers) in sorted(
                stats.stats.items(), key=lambda item: -item[1][3]):
            if name in PARTS and ("estimator" in path or "can" in path):
                print(f"  {1e3 * cumulative / cycles:8.3f}  {name}  ({Path(path).name}:{line})")
    finally:
        player.terminate()
        player.wait()
        link.close()


if __name__ == "__main__":
    main()
