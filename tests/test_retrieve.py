"""scenes.retrieve's pieces that need no simulation: sampling, estimates, the handle track."""

import types

import numpy as np


def test_retrieval_helpers():
    from scenes.config import get_scene
    from scenes.retrieve import evenly, expected_motion_time

    assert evenly(10, 4) == [0, 3, 6, 9] and evenly(3, 6) == [0, 1, 2]
    cfg = get_scene("sofa")
    rc = cfg.retrieval
    t = expected_motion_time(cfg, np.array([0.3, 0.0, 0.6]))
    assert t > rc.release_settle_time and np.isfinite(t)


def test_env_records_the_handle_with_each_recorded_frame():
    from scenes.env import GarmentPileEnv

    env = GarmentPileEnv.__new__(GarmentPileEnv)  # no pile: only the recording hook runs
    gripper = types.SimpleNamespace(position=np.zeros(3), active=True)
    env._gripper = gripper
    env.record_every, env.frames, env._frame_count, env.handle_frames = 2, [], 0, []
    seen = []
    env.on_frame = seen.append
    state = types.SimpleNamespace(positions=lambda: np.zeros((1, 3), np.float32))
    for k in range(5):
        gripper.position = np.array([0.1 * k, 0.0, 0.5])
        gripper.active = k < 4
        env._record(state, k / 60)
    assert len(seen) == 5  # every frame reaches the progress bar
    assert [t for t, _ in env.frames] == [t for t, _, _ in env.handle_frames] == [0, 2 / 60, 4 / 60]
    np.testing.assert_allclose(env.handle_frames[1][1], [0.2, 0.0, 0.5])
    assert [a for _, _, a in env.handle_frames] == [True, True, False]
