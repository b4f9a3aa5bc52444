"""Benchmark of the firmware loop with the real clock and a real estimation load.

    python bench/loop.py [--duration 60] [--rate 50] [--spin-ms 2] [--no-record] [--json]

The loop (`firmware_py.runtime.loop.FirmwareLoop`) runs on `MonotonicClock` at ``--rate`` Hz for
``--duration`` s with: a fake base (`drivers.fakes.FakeBase`) moving a unicycle plant,
bearing frames of a 100-landmark paper-scale world (10-30 m) measured at every cycle
with 0.2 deg noise and 30 % wrong matches (the initial and target views are clean, so
about 30 % of the 100 triplets are outliers), `firmware_py.core.tensor.estimate_tensor`
(RANSAC) on every frame, the real `HomingController` (paper pose 1, tau = 100 s), the
supervisor (estimate-quality hold disabled so that every run lasts the whole duration),
and a threaded run record in a temporary directory.

Reports wake-up jitter (p50/p99/max), cycle compute time (p50/p99/max), overruns and
missed deadlines. Goal on the project machine: p99 jitter <= 2 ms and zero overruns.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
from pathlib import Path

# small matrices: a multi-threaded BLAS only adds wake-ups and contention (set before numpy)
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

from drivers.fakes import FakeBase, SensorBearingSource  # noqa: E402
from firmware_py.app.config import Tt1dConfig  # noqa: E402
from firmware_py.app.wiring import Transport, build_loop  # noqa: E402
from firmware_py.core.clock import MonotonicClock  # noqa: E402
from firmware_py.runtime.loop import LoopConfig  # noqa: E402
from firmware_py.runtime.records import RunRecord  # noqa: E402
from firmware_py.runtime.supervisor import SupervisorConfig  # noqa: E402
from hil_sim.config import PAPER_SCENE, SensorConfig  # noqa: E402
from hil_sim.plant import Unicycle  # noqa: E402
from hil_sim.sensor import BearingSensor  # noqa: E402
from hil_sim.world import LandmarkWorld  # noqa: E402

INITIAL = (-8.0, -12.0, math.radians(-33.69))


class CleanFirstSource(SensorBearingSource):
    """The first frame (which becomes the initial view) has no wrong matches."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self._first = True

    def poll(self):
        if self._first:
            self._first = False
            return self.sensor.measure(self.pose(), stamp=self.clock.now(), outliers=False)
        return super().poll()


def run(duration: float, rate: float, spin_ms: float, seed: int = 0, record: bool = True):
    clock = MonotonicClock(spin_s=spin_ms / 1e3)
    ss = np.random.SeedSequence(seed).spawn(3)
    world = LandmarkWorld.random(np.random.default_rng(ss[0]), PAPER_SCENE,
                                 path=[INITIAL[:2], (0.0, 0.0)])
    sensor = BearingSensor(world, SensorConfig(noise_deg=0.2, outlier_ratio=0.3),
                           np.random.default_rng(ss[1]))
    plant = Unicycle(INITIAL)
    base = FakeBase(arm_polls=2, plant=plant)
    source = CleanFirstSource(sensor, lambda: plant.pose, clock, rate_hz=rate)
    target = sensor.measure((0.0, 0.0, 0.0), outliers=False)
    cfg = LoopConfig(rate_hz=rate, spin_s=spin_ms / 1e3)
    # timing, not homing, is measured: the run must last the whole duration, so the
    # estimate-quality hold is disabled (an untrustworthy estimate still gives a zero
    # command through the controller, and estimation runs on every frame regardless)
    supervisor = SupervisorConfig(max_run_time=duration + 10.0,
                                  estimate_timeout=duration + 10.0, max_hold_time=None)
    tmp = tempfile.TemporaryDirectory(prefix="tt1d-bench-loop-")
    rec = RunRecord.create(tmp.name, {"bench": "loop"}) if record else False
    transport = Transport(driver=base, source=source, target=target,
                          rng=np.random.default_rng(ss[2]))
    loop = build_loop(Tt1dConfig(loop=cfg, supervisor=supervisor), clock=clock,
                      transport=transport, record=rec).loop
    n = int(round(duration * rate))
    res = loop.run(max_cycles=n)
    t = res.timing
    n_trip = len(target)
    out = {
        "duration_s": duration, "rate_hz": rate, "spin_ms": spin_ms, "cycles": res.cycles,
        "jitter_p50_ms": t["jitter"]["p50_ms"], "jitter_p99_ms": t["jitter"]["p99_ms"],
        "jitter_max_ms": t["jitter"]["max_ms"],
        "cycle_p50_ms": t["compute"]["p50_ms"], "cycle_p99_ms": t["compute"]["p99_ms"],
        "cycle_max_ms": t["compute"]["max_ms"],
        "overruns": res.overruns, "missed_deadlines": res.missed_deadlines,
        "result": res.result, "fault": res.fault,
        "final_phase": str(res.final_phase), "triplets": n_trip, "outlier_ratio": 0.3,
        "goal_met": bool(t["jitter"]["p99_ms"] <= 2.0 and res.overruns == 0),
    }
    tmp.cleanup()
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0, help="s of real time")
    ap.add_argument("--rate", type=float, default=50.0, help="loop rate, Hz")
    ap.add_argument("--spin-ms", type=float, default=2.0,
                    help="busy-wait before each deadline, ms (0: sleep only)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-record", action="store_true", help="no run record (no disk I/O)")
    ap.add_argument("--json", action="store_true", help="print JSON instead of a table")
    args = ap.parse_args(argv)
    if not (args.duration > 0 and args.rate > 0 and args.spin_ms >= 0):
        ap.error("duration and rate must be > 0, spin-ms >= 0")
    out = run(args.duration, args.rate, args.spin_ms, args.seed, not args.no_record)
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"loop benchmark: {out['duration_s']:g} s at {out['rate_hz']:g} Hz, "
              f"{out['triplets']} triplets, 30% outliers, spin {out['spin_ms']:g} ms")
        print(f"{'metric':<24}{'value':>12}")
        for key, label in (("jitter_p50_ms", "jitter p50 (ms)"), ("jitter_p99_ms",
                           "jitter p99 (ms)"), ("jitter_max_ms", "jitter max (ms)"),
                           ("cycle_p50_ms", "cycle p50 (ms)"), ("cycle_p99_ms",
                           "cycle p99 (ms)"), ("cycle_max_ms", "cycle max (ms)")):
            print(f"{label:<24}{out[key]:>12.3f}")
        for key in ("cycles", "overruns", "missed_deadlines"):
            print(f"{key:<24}{out[key]:>12d}")
        print(f"{'goal (p99<=2ms, 0 over)':<24}{'met' if out['goal_met'] else 'NOT met':>12}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
