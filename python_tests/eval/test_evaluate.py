"""The evaluation harness on a saved policy: eval_info.json schema, compiled rollouts in worker
processes, videos and plots; the CLI's collect/eval commands and their argument checks."""

from __future__ import annotations

import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

pytest.importorskip("metaworld")

import mode  # noqa: E402
from mode.cli import main  # noqa: E402
from mode.envs.collect import collect_metaworld  # noqa: E402
from mode.envs.runner import WorkerStartError  # noqa: E402
from mode.eval import FORMAT, evaluate  # noqa: E402

TINY = dict(embed_dim=32, n_layers=2, n_heads=4, attn_dropout=0.0, resid_dropout=0.0,
            mlp_dropout=0.0)


@pytest.fixture(scope="module")
def reach_data(tmp_path_factory):
    path = tmp_path_factory.mktemp("demos") / "reach.hdf5"
    collect_metaworld("reach", 2, path, workers=0, progress=False)
    return path


def save_policy(data, directory, goal="task"):
    ds = mode.DemoDataset(data, ["state"], chunk=5, goal_key="state" if goal == "state" else None)
    cfg = mode.PolicyConfig.create("small", state_dim=39, action_dim=4, chunk=5, goal=goal,
                                   task_vocab=sorted(set(ds.instructions.values())), task_dim=16,
                                   model_overrides=TINY)
    mode.MoDEPolicy(cfg, mode.NormStats.compute(ds, ["state"])).save_pretrained(directory)
    return directory


def test_eval_info_schema_with_compiled_policy_in_workers(reach_data, tmp_path):
    policy = save_policy(reach_data, tmp_path / "policy")
    out = tmp_path / "eval"
    info = evaluate(str(policy), "reach", 2, seeds=[0, 1], out=out, workers=1, compiled=True,
                    videos=1, progress=False)
    saved = json.loads((out / "eval_info.json").read_text())
    assert saved["format"] == FORMAT and saved["compiled"] is True
    assert saved["tasks"] == ["reach-v3"] and saved["seeds"] == [0, 1]
    assert len(saved["episodes"]) == 4
    for e in saved["episodes"]:
        assert set(e) >= {"task", "seed", "episode", "layout_seed", "success", "length",
                          "wall_s", "step_ms_mean", "replans", "replan_ms_median", "error",
                          "video"}
        assert e["error"] is None and isinstance(e["success"], bool)
        assert 1 <= e["length"] <= 500
        assert e["replans"] == -(-e["length"] // 5)     # one chunk of 5 per 5 steps
    assert len({e["layout_seed"] for e in saved["episodes"]}) == 4
    task = saved["per_task"]["reach-v3"]
    assert set(task["per_seed"]) == {"0", "1"} and 0 <= task["success_mean"] <= 1
    # lerobot-eval's fields: beside mode's, and exactly in lerobot_eval_info.json.
    lerobot = json.loads((out / "lerobot_eval_info.json").read_text())
    assert saved["overall"] == lerobot["overall"] and saved["per_group"] == lerobot["per_group"]
    successes = [e["success"] for e in saved["episodes"]]
    assert lerobot["overall"]["pc_success"] == pytest.approx(100 * np.mean(successes))
    assert lerobot["overall"]["n_episodes"] == 4
    assert lerobot["per_task"][0]["task_group"] == "metaworld" and lerobot["per_task"][0]["task_id"] == 0
    metrics = lerobot["per_task"][0]["metrics"]
    assert metrics["successes"] == successes
    assert metrics["sum_rewards"] == [e["sum_reward"] for e in saved["episodes"]]
    assert all(e["max_reward"] <= e["sum_reward"] + 1e-9 for e in saved["episodes"])
    agg = saved["aggregate"]
    assert agg["episodes"] == 4 and agg["replan_ms_median"] > 0 and agg["wall_s"] > 0
    videos = [e["video"] for e in saved["episodes"] if e["video"]]
    assert len(videos) == 1 and os.path.getsize(videos[0]) > 1000
    assert (out / "success.png").is_file() and info["plot"] == str(out / "success.png")
    # The machine record names the CPU model (not just "x86_64") and the installed build.
    from mode.inference.native import build_info, cpu_info
    machine = saved["machine"]
    assert machine["cpu"] == cpu_info()["model"] and machine["cores"] >= 1
    assert machine["kernel_isa"] == cpu_info()["kernel_isa"]
    assert machine["mode_commit"] == build_info()["commit"] and machine["mode_commit"]


def test_async_rollouts_equal_synchronous_ones_when_nothing_overlaps(reach_data, tmp_path):
    # lead 0, "switch", "wait": the same chunks from the same observations and noise as the
    # synchronous policy, so the same episodes; lead 2 with ensembling runs and is recorded.
    policy = save_policy(reach_data, tmp_path / "policy")
    runs = {name: evaluate(str(policy), "reach", 1, out=tmp_path / name, workers=0,
                           compiled=True, asynchronous=asynchronous, progress=False)
            for name, asynchronous in [
                ("sync", None),
                ("async0", {"lead": 0, "join": "switch", "on_late": "wait"}),
                ("async2", {"lead": 2, "n_action_steps": 3, "join": "ensemble"})]}
    sync, same = runs["sync"]["episodes"][0], runs["async0"]["episodes"][0]
    assert (same["success"], same["length"]) == (sync["success"], sync["length"])
    # The same actions at every step give the same dense rewards (an untrained policy's
    # (False, 500) would match on success and length alone).
    assert (same["sum_reward"], same["max_reward"]) == (sync["sum_reward"], sync["max_reward"])
    assert sync["sum_reward"] > 0
    saved = json.loads((tmp_path / "async2" / "eval_info.json").read_text())
    assert saved["async"] == {"lead": 2, "n_action_steps": 3, "join": "ensemble"}
    agg = saved["aggregate"]
    assert saved["episodes"][0]["error"] is None
    assert 0 < agg["step_ms_p50"] <= agg["step_ms_p99"]
    with pytest.raises(ValueError, match="scripted expert"):
        evaluate(None, "reach", 1, asynchronous={"lead": 1}, progress=False)


def test_precision_auto_runs_and_records_the_choice_of_compile_cached(reach_data, tmp_path):
    """weights = compute = "auto": each episode runs compile_cached(precision="auto") and
    records the compute it chose, the one the same call makes in this process; an
    uncompiled episode records none, and a half-auto pair is refused."""
    policy = save_policy(reach_data, tmp_path / "policy")
    info = evaluate(str(policy), "reach", 1, out=tmp_path / "auto", workers=0, compiled=True,
                    weights="auto", compute="auto", progress=False)
    expected = mode.compile_cached(mode.MoDEPolicy.from_pretrained(policy)).fast.compute
    assert [e["precision"] for e in info["episodes"]] == [expected]
    plain = evaluate(str(policy), "reach", 1, out=tmp_path / "plain", workers=0, progress=False)
    assert plain["episodes"][0]["precision"] is None
    with pytest.raises(ValueError, match="give both as 'auto'"):
        evaluate(str(policy), "reach", 1, workers=0, compiled=True, weights="auto",
                 progress=False)


def test_image_only_policy_evaluates_through_both_paths(tmp_path):
    # Its observation must carry the camera images and no state: the policy refuses unknown keys.
    data = tmp_path / "reach_img.hdf5"
    collect_metaworld("reach", 1, data, cameras=["corner"], size=32, workers=0, progress=False)
    ds = mode.DemoDataset(data, ["corner_image"], chunk=5)
    cfg = mode.PolicyConfig.create("small", state_dim=0, action_dim=4, chunk=5, state_key=None,
                                   cameras=["corner"], image_size=32, task_dim=16,
                                   task_vocab=sorted(set(ds.instructions.values())),
                                   model_overrides=TINY)
    policy = tmp_path / "policy"
    mode.MoDEPolicy(cfg, mode.NormStats.compute(ds, [])).save_pretrained(policy)
    for compiled in (False, True):
        info = evaluate(str(policy), "reach", 1, seeds=[0], workers=1, compiled=compiled,
                        progress=False)
        (episode,) = info["episodes"]
        assert episode["error"] is None, episode["error"]
        assert episode["replans"] == -(-episode["length"] // 5)


def test_goal_state_policies_are_refused_with_the_reason(reach_data, tmp_path):
    policy = save_policy(reach_data, tmp_path / "policy", goal="state")
    with pytest.raises(WorkerStartError, match="goal-state policy"):
        evaluate(str(policy), "reach", 1, workers=1, progress=False)
    with pytest.raises(ValueError, match="no such directory"):
        evaluate(str(tmp_path / "nothing"), "reach", 1, progress=False)


def test_training_with_validation_rollouts(reach_data, tmp_path, capsys):
    # --val-rollouts: success of the EMA policy on held-out layouts of the data's tasks,
    # logged in the history like the loss.
    out = tmp_path / "run"
    assert main(["train", "--data", str(reach_data), "--out", str(out), "--chunk", "5",
                 "--val-every", "2", "--val-rollouts", "1", "steps=2", "batch_size=8",
                 "embed_dim=32", "n_layers=2", "n_heads=4", "task_dim=16",
                 "progress=false"]) == 0
    history = json.loads((out / "history.json").read_text())
    assert "val_success" not in history[0]
    # The logged figure is the mean of the rollouts kept beside the run.
    info = json.loads((out / "val_rollouts" / "step_00000002" / "eval_info.json").read_text())
    outcomes = [float(e["success"]) for e in info["episodes"]]
    assert len(outcomes) == 1 and history[-1]["val_success"] == sum(outcomes) / len(outcomes)
    synthetic = tmp_path / "synthetic.hdf5"
    mode.write_demos(synthetic, [{"actions": np.zeros((12, 4), np.float32),
                                  "obs": {"state": np.zeros((12, 39), np.float32)},
                                  "instruction": "x"}])
    with pytest.raises(SystemExit, match="not Meta-World data"):
        main(["train", "--data", str(synthetic), "--out", str(tmp_path / "s"),
              "--val-every", "1", "--val-rollouts", "1", "steps=1"])


def test_inference_settings_reach_the_workers_and_bad_ones_are_refused_first(reach_data,
                                                                              tmp_path, capsys):
    """settings={"n_action_steps": 2}: the workers' policy replans every 2 steps instead of its
    saved 5, the record says so; an unknown key, a bad value and a setting AsyncPolicy refuses
    are errors before any episode runs; the CLI's --setting passes JSON values."""
    policy = save_policy(reach_data, tmp_path / "policy")
    info = evaluate(str(policy), "reach", 1, out=tmp_path / "n2", workers=1, compiled=True,
                    settings={"n_action_steps": 2}, progress=False)
    e = info["episodes"][0]
    assert e["error"] is None and e["replans"] == -(-e["length"] // 2)
    assert json.loads((tmp_path / "n2" / "eval_info.json").read_text())["settings"] == \
        {"n_action_steps": 2}
    for settings, message in [({"embed_dim": 64}, "not inference settings"),
                              ({"n_action_steps": 9}, "n_action_steps=9"),
                              ({"replan_on_switch": [3]}, "synchronous action queue")]:
        with pytest.raises(ValueError, match=message):
            evaluate(str(policy), "reach", 1, workers=0, settings=settings, progress=False,
                     asynchronous={"lead": 1} if "replan_on_switch" in settings else None)
    with pytest.raises(ValueError, match="scripted expert has no policy settings"):
        evaluate(None, "reach", 1, settings={"n_action_steps": 2}, progress=False)
    out = tmp_path / "cli"
    assert main(["eval", "--policy", str(policy), "--benchmark", "reach", "--episodes-per-task",
                 "1", "--workers", "0", "--setting", "n_action_steps=1", "--out", str(out)]) == 0
    saved = json.loads((out / "eval_info.json").read_text())
    assert saved["settings"] == {"n_action_steps": 1}
    assert saved["episodes"][0]["replans"] == saved["episodes"][0]["length"]


def test_cli_collect_and_eval(tmp_path, capsys):
    data = tmp_path / "d.hdf5"
    assert main(["collect", "metaworld", "--tasks", "drawer-close", "--episodes", "1",
                 "--out", str(data), "--workers", "0"]) == 0
    assert "expert success rate 1.000" in capsys.readouterr().out
    assert mode.DemoDataset(data, ["state"]).action_dim == 4
    out = tmp_path / "ev"
    assert main(["eval", "--policy", "expert", "--benchmark", "drawer-close",
                 "--episodes-per-task", "2", "--workers", "0", "--out", str(out)]) == 0
    assert "drawer-close-v3" in capsys.readouterr().out
    assert json.loads((out / "eval_info.json").read_text())["aggregate"]["success_mean"] == 1.0


@pytest.mark.parametrize("argv, message", [
    (["collect", "metaworld", "--episodes", "0", "--out", "x.hdf5"], "must be > 0"),
    (["collect", "metaworld", "--tasks", "nope", "--out", "x.hdf5"], "unknown Meta-World task"),
    (["collect", "metaworld", "--descent-noise", "0.03", "--out", "x.hdf5"],
     "only LIBERO collection has a scripted expert with these settings"),
    (["collect", "metaworld", "--action-noise", "0.1", "--out", "x.hdf5"],
     "only LIBERO collection has a scripted expert with these settings"),
    (["collect", "metaworld", "--expert-revision", "1", "--out", "x.hdf5"],
     "only LIBERO collection has a scripted expert with these settings"),
    (["eval", "--policy", "expert", "--episodes-per-task", "many"], "is not an integer"),
    (["eval", "--policy", "expert", "--seeds", "1", "1"], "distinct"),
    (["eval", "--policy", "/no/such/dir"], "no such directory"),
    (["eval", "--policy", "expert", "--precision", "auto"], "--precision auto needs --compiled"),
    (["eval", "--policy", "expert", "--setting", "n_action_steps"], "expected KEY=VALUE"),
    (["eval", "--policy", "expert", "--setting", "n_action_steps=five"], "is not JSON"),
])
def test_cli_rejects_bad_arguments(argv, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    text = str(exit_info.value.code) + capsys.readouterr().err
    assert exit_info.value.code != 0 and message in text


def test_cli_collect_libero_passes_the_perturbation_settings(tmp_path, monkeypatch):
    """mode collect libero --action-noise / --noise-correlation / --descent-noise /
    --rotation-noise / --expert-revision reach collect_libero as they were given (the
    expert's default revision, REVISION, when none is given)."""
    import mode.envs.libero_collect as libero_collect
    seen = {}

    def fake(suite, episodes, out, **kw):
        seen.update(kw, suite=suite, episodes=episodes)
        return {"file": str(out), "episodes": 0, "tasks": {}, "expert_success_rate": 1.0,
                "wall_s": 0.0}
    monkeypatch.setattr(libero_collect, "collect_libero", fake)
    argv = ["collect", "libero", "--suite", "libero_object", "--episodes", "3", "--out",
            str(tmp_path / "d.hdf5"), "--action-noise", "0.1", "--noise-correlation", "0.8",
            "--descent-noise", "0.03"]
    assert main(argv) == 0
    assert (seen["suite"], seen["episodes"], seen["action_noise"], seen["noise_correlation"],
            seen["descent_noise"], seen["rotation_noise"]) == ("libero_object", 3, 0.1, 0.8,
                                                               0.03, False)
    from mode.envs.libero_expert import REVISION
    assert seen["expert_revision"] == REVISION
    assert main(argv + ["--rotation-noise"]) == 0 and seen["rotation_noise"] is True
    assert main(argv + ["--expert-revision", "1"]) == 0 and seen["expert_revision"] == 1


def test_rollout_measures_the_action_jump_at_seams_and_within_chunks():
    """harness.rollout: mean |a_t - a_{t-1}| over action dimensions, split by agent.seam, by
    hand on a fixed action sequence."""
    from mode.eval.harness import rollout

    class Env:
        t = 0

        def reset(self, seed):
            self.t = 0
            return None

        def policy_obs(self, obs):
            return {}

        def step(self, action):
            self.t += 1
            return None, False, self.t == 6

    actions = [[0, 0], [1, 1], [2, 0], [5, 4], [5, 5], [1, 1]]   # chunks of 3: seam at t = 3

    class Agent:
        def reset(self):
            self.t = 0

        def select_action(self, obs):
            self.seam = self.t == 3
            self.t += 1
            return np.array(actions[self.t - 1], np.float32)

    out = rollout(Env(), Agent(), layout_seed=0)
    # Within chunks: |[1,1]-[0,0]| = 1, |[2,0]-[1,1]| = 1, |[5,5]-[5,4]| = 0.5, |[1,1]-[5,5]| = 4.
    assert out["inner_jump"] == pytest.approx((1 + 1 + 0.5 + 4) / 4)
    assert out["seam_jump"] == pytest.approx((3 + 4) / 2)                  # [5,4] - [2,0]
