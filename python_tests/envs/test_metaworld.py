"""Meta-World: tasks and instructions, seeded layouts, collection + replay, rendering orientation,
and the evaluation harness driving the scripted expert."""

from __future__ import annotations

import json
import math
import os

os.environ.setdefault("MUJOCO_GL", "egl")        # before mujoco is first imported

import numpy as np
import pytest

pytest.importorskip("metaworld")

import mode  # noqa: E402
from mode.envs import INSTRUCTIONS, MT10, MT50, MetaWorldTask, ScriptedExpert, resolve_tasks  # noqa: E402
from mode.envs.collect import collect_metaworld, collect_seed  # noqa: E402
from mode.envs.metaworld import policy_obs  # noqa: E402
from mode.eval import FORMAT, eval_seed, evaluate  # noqa: E402


def test_an_instruction_for_every_metaworld_task():
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS, MT10_V3
    assert list(INSTRUCTIONS) == list(ALL_V3_ENVIRONMENTS) and len(MT50) == 50
    assert list(MT10) == list(MT10_V3)
    assert len(set(INSTRUCTIONS.values())) == 50 and all(INSTRUCTIONS.values())


def test_resolve_tasks():
    assert resolve_tasks("mt10") == list(MT10)
    assert resolve_tasks("metaworld-mt50") == list(MT50)
    assert resolve_tasks("reach,drawer-open-v3") == ["reach-v3", "drawer-open-v3"]
    with pytest.raises(ValueError, match="unknown Meta-World task"):
        resolve_tasks("reach,fly-to-the-moon")


def test_seeds_give_fresh_reproducible_layouts():
    env = MetaWorldTask("push")
    a, b, c = (env.reset(s)["state"] for s in (7, 7, 8))
    assert a.shape == (39,) and a.dtype == np.float32
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a[36:], c[36:])      # the goal moved: a new layout
    assert eval_seed(0, "push-v3", 0) > collect_seed("window-close-v3", 10 ** 5)


def test_bad_actions_are_refused():
    env = MetaWorldTask("reach")
    env.reset(0)
    with pytest.raises(ValueError, match="4 finite numbers"):
        env.step(np.array([0.0, np.nan, 0.0, 0.0]))
    with pytest.raises(ValueError, match="4 finite numbers"):
        env.step(np.zeros(3))


def test_collected_episodes_replay_from_their_seed(tmp_path):
    path = tmp_path / "reach.hdf5"
    summary = collect_metaworld("reach", 2, path, workers=0, progress=False)
    assert summary["episodes"] == 2 and summary["tasks"]["reach-v3"]["expert_success_rate"] == 1
    ds = mode.DemoDataset(path, ["state"], chunk=10)
    assert ds.action_dim == 4 and ds.obs_shapes["state"] == (39,)
    assert set(ds.instructions.values()) == {INSTRUCTIONS["reach-v3"]}
    import h5py
    with h5py.File(path) as f:
        for name in ("demo_0", "demo_1"):
            g = f["data"][name]
            actions, states = g["actions"][:], g["obs/state"][:]
            assert np.abs(actions).max() <= 1.0
            env = MetaWorldTask(str(g.attrs["task"]))
            obs = env.reset(int(g.attrs["seed"]))
            success = False
            for t, action in enumerate(actions):
                np.testing.assert_array_equal(obs["state"], states[t])
                obs, success, done = env.step(action)
                assert done == (t == len(actions) - 1)
            assert success


def test_a_held_out_collection_starts_at_its_first_attempt(tmp_path):
    from mode.envs.collect import SEEDS_PER_TASK, collect_seed
    import h5py
    path = tmp_path / "held_out.hdf5"
    collect_metaworld("reach", 2, path, workers=0, progress=False, first_attempt=500)
    with h5py.File(path) as f:
        seeds = sorted(int(g.attrs["seed"]) for g in f["data"].values())
    assert seeds == [collect_seed("reach-v3", 500), collect_seed("reach-v3", 501)]
    # 3 attempts per demonstration asked for must stay inside the task's seeds
    with pytest.raises(ValueError, match="first_attempt=999995: attempts 999995..1000000"):
        collect_metaworld("reach", 2, tmp_path / "x.hdf5", workers=0, progress=False,
                          first_attempt=SEEDS_PER_TASK - 5)
    with pytest.raises(ValueError, match="first_attempt=-1"):
        collect_metaworld("reach", 1, tmp_path / "x.hdf5", workers=0, progress=False,
                          first_attempt=-1)


def _project(env: MetaWorldTask, camera: str, point: np.ndarray) -> tuple[float, float]:
    """(row, col) of a world point in the right-side-up image: the pinhole camera model, turned
    by 180 degrees when the camera's own up axis points at the floor."""
    import mujoco
    m, d = env.env.model, env.env.data
    cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    R = d.cam_xmat[cam].reshape(3, 3)
    x, y, z = R.T @ (point - d.cam_xpos[cam])                # camera looks along -z, y is up
    f = env.size / 2 / math.tan(math.radians(m.cam_fovy[cam]) / 2)
    row, col = env.size / 2 - f * y / -z, env.size / 2 + f * x / -z
    if R[2, 1] < 0:                                          # up axis (column y) points down
        row, col = env.size - row, env.size - col
    return row, col


@pytest.mark.parametrize("camera", ["corner", "corner2", "topview", "gripperPOV"])
def test_rendered_images_are_right_side_up(camera):
    env = MetaWorldTask("push", cameras=[camera], size=96)
    obs = env.reset(3)
    image = obs[f"{camera}_image"]
    assert image.shape == (96, 96, 3) and image.dtype == np.uint8 and image.std() > 5
    seg = env.render_segmentation(camera)
    d = env.env.data
    right, turned = [], []                # centroid errors as rendered, and turned by 180 deg
    for geom in np.unique(seg[seg >= 0]):
        rows, cols = np.nonzero(seg == geom)
        if not 6 <= len(rows) <= seg.size // 4:          # visible, not a backdrop
            continue
        r, c = _project(env, camera, d.geom_xpos[geom])
        right.append(math.hypot(rows.mean() - r, cols.mean() - c))
        turned.append(math.hypot(95 - rows.mean() - r, 95 - cols.mean() - c))
    assert len(right) >= 2
    assert np.median(right) < 6.0, right
    assert np.median(right) < np.median(turned) / 2, (right, turned)
    env.close()


def test_corner_cameras_are_mounted_upside_down_and_get_rotated():
    env = MetaWorldTask("reach")
    env.reset(0)
    assert env._flipped("corner") and not env._flipped("topview")


def test_policy_obs_uses_lerobot_keys():
    env = MetaWorldTask("reach", cameras=["gripperPOV"], size=32)
    obs = policy_obs(env.reset(0), env.instruction)
    assert obs["observation.state"].shape == (1, 39)
    assert obs["observation.images.gripperPOV"].shape == (1, 3, 32, 32)
    assert obs["task"] == [INSTRUCTIONS["reach-v3"]]
    # An image-only policy gets no state (it refuses unknown observation keys).
    assert set(policy_obs(env.reset(0), env.instruction, state=False)) == {
        "observation.images.gripperPOV", "task"}
    env.close()


def test_harness_reproduces_the_scripted_expert(tmp_path):
    tasks, n = ["reach-v3", "drawer-close-v3"], 4
    direct = {}
    for task in tasks:                          # the expert run by hand on the same layouts
        env, expert = MetaWorldTask(task), ScriptedExpert(task)
        for k in range(n):
            obs = env.reset(eval_seed(0, task, k))
            done = False
            steps = 0
            while not done:
                obs, success, done = env.step(expert.select_action(
                    policy_obs(obs, env.instruction))[0])
                steps += 1
            direct[task, k] = (success, steps)
    info = evaluate(None, tasks, n, seeds=[0], out=tmp_path, workers=0, progress=False)
    for e in info["episodes"]:
        assert (e["success"], e["length"]) == direct[e["task"], e["episode"]]
    expected = np.mean([s for s, _ in direct.values()])
    assert info["aggregate"]["success_mean"] == pytest.approx(expected)
    saved = json.loads((tmp_path / "eval_info.json").read_text())
    assert saved["format"] == FORMAT and saved["agent"] == "scripted-expert"
    assert (tmp_path / "success.png").stat().st_size > 1000
