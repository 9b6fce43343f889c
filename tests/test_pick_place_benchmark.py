"""benchmarks/pick_place.py: what it calls thrown (a fake env, no simulation), bad input."""

import importlib.util
import pathlib
import subprocess
import sys
from types import SimpleNamespace

import numpy as np

BENCH = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "pick_place.py"


def _bench():
    spec = importlib.util.spec_from_file_location("pick_place_bench", BENCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


class _FakeEnv:
    """Two garments of 4 particles; held for 3 frames, then released; ``after`` gives
    garment 1's height (m) over the frames after the release."""

    def __init__(self, after):
        self.after = after
        self.x = np.zeros((8, 3))
        self.v = np.zeros((8, 3))
        gripper = SimpleNamespace(active=True)
        self.pile = SimpleNamespace(
            model=SimpleNamespace(data=SimpleNamespace(particle_garment=np.repeat([0, 1], 4))),
            positions=lambda: self.x.copy(), state=SimpleNamespace(velocities=lambda: self.v),
            control=SimpleNamespace(grippers=[gripper]))
        self.on_frame = None

    def restore(self, snap):
        self.x[:] = 0.0
        self.x[:, 2] = 0.5

    def pick_place(self, pick, place):
        gripper = self.pile.control.grippers[0]
        gripper.active = True
        for _ in range(3):
            self.on_frame(0.0)
        gripper.active = False
        for z in self.after:
            self.v[4:, 2] = (z - self.x[4, 2]) * 60.0
            self.x[4:, 2] = z
            self.on_frame(0.0)
        return SimpleNamespace(reason=SimpleNamespace(value="success"), success=True, held=(1,))


def test_cloth_rising_after_the_release_counts_as_thrown_and_settling_does_not():
    bench = _bench()
    thrown = bench.run_attempt(_FakeEnv([0.6, 0.8, 1.1, 0.9]), None, None, None)
    assert thrown["thrown"] and abs(thrown["rise"] - 0.6) < 1e-9
    assert abs(thrown["peak_median_speed"] - 18.0) < 1e-6  # 0.3 m in a frame
    settled = bench.run_attempt(_FakeEnv([0.52, 0.5, 0.45]), None, None, None)
    assert not settled["thrown"] and settled["rise"] < bench.THROWN_RISE


def test_bad_counts_are_one_line_errors():
    out = subprocess.run([sys.executable, str(BENCH), "--piles", "0"], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 2 and "--piles: must be an integer >= 1, got '0'" in out.stderr
