"""The committed checkpoints (checkpoints/*/, experiments/publish_checkpoint.py): each is the
files its card hashes, under 16 MB, loads, gives the actions recorded with it on its own probe
(PyTorch exactly to float tolerance, compile_cached to 1e-4), and scores what the committed
summary of its run says."""

import hashlib
import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

import mode

ROOT = Path(__file__).resolve().parents[1]
CARDS = sorted((ROOT / "checkpoints").glob("*/card.json"))


def test_there_is_a_committed_checkpoint():
    assert CARDS, "checkpoints/ holds no card.json"


@pytest.fixture(params=CARDS, ids=lambda p: p.parent.name)
def card(request):
    return {**json.loads(request.param.read_text()), "_dir": request.param.parent}


def test_files_are_the_ones_the_card_hashes(card):
    folder = card["_dir"]
    names = {p.name for p in folder.iterdir()}
    assert names == set(card["sha256"]) | {"card.json"}
    for name, digest in card["sha256"].items():
        assert hashlib.sha256((folder / name).read_bytes()).hexdigest() == digest, name
    size = sum((folder / n).stat().st_size for n in card["sha256"])
    assert size <= 16 * 2**20


def test_it_acts_as_when_published(card):
    policy = mode.MoDEPolicy.from_pretrained(card["_dir"]).eval()
    expected = load_file(str(card["_dir"] / "expected_actions.safetensors"))
    probe = card["probe"]
    noise = torch.randn(probe["batch"], policy.config.model.action_horizon,
                        policy.config.action_dim,
                        generator=torch.Generator().manual_seed(probe["noise_seed"]))
    torch.testing.assert_close(noise, expected["noise"], rtol=0, atol=0)
    obs = policy.probe_observation(probe["batch"], probe["seed"])
    torch.testing.assert_close(policy.predict_action_chunk(obs, noise=noise),
                               expected["actions"], rtol=1e-5, atol=1e-5)
    fast = mode.compile_cached(policy, precision="float32")
    torch.testing.assert_close(fast.predict_action_chunk(obs, noise=noise),
                               expected["actions"], rtol=1e-4, atol=1e-4)


def test_the_card_matches_the_committed_summary(card):
    summary = json.loads((ROOT / card["summary"]).read_text())
    assert summary["git"] == card["summary_git"]
    assert summary["success_mean"] == card["success_mean"]
    assert summary["steps"] == card["steps"] and summary["seed"] == card["seed"]
    final = summary.get("final") or summary["curve"][-1]
    assert final["per_task"] == card["per_task"] and final["episodes"] == card["episodes"]
    assert card["eval_command"].startswith(f"mode eval --policy checkpoints/{card['name']} ")


def test_its_command_reproduced_the_run_episode_by_episode(card):
    """experiments/results/checkpoint_<name>_eval.json: the eval_info.json its eval_command
    wrote from a checkout; on the run's kernel level every episode's outcome is the diagnosis
    run's. On another level (AVX2 against AVX-512: fp32 sums in another order, actions that
    differ by about 1e-7) a contact can go the other way: at most 1% of the episodes may differ
    (measured: 3 of 500 for the 15000-step LIBERO-Object checkpoint, avx512 run, avx2 command)."""
    path = ROOT / "experiments" / "results" / f"checkpoint_{card['name']}_eval.json"
    if not path.is_file():
        pytest.skip(f"{path.name}: the command has not been run and committed yet")
    info = json.loads(path.read_text())
    summary = json.loads((ROOT / card["summary"]).read_text())
    ran = {(e["task"], e["episode"]): bool(e["success"]) for e in info["episodes"]}
    # The card's figure is the run's largest evaluation: its final one where it has one.
    final = summary.get("final") or {"outcomes": summary["outcomes"][str(card["steps"])]}
    recorded = {(t, k): ok for t, k, ok in final["outcomes"]}
    assert set(ran) == set(recorded)
    differ = [k for k in ran if ran[k] != recorded[k]]
    run_level = (summary.get("final") or summary).get("machine", summary["machine"])["kernel_isa"]
    if info["machine"]["kernel_isa"] == run_level:
        assert not differ, differ
    else:
        assert len(differ) <= 0.01 * len(ran), differ
    assert info["aggregate"]["success_mean"] == pytest.approx(
        card["success_mean"], abs=len(differ) / len(ran) + 1e-9)
    benchmark = "metaworld" if card["setup"].startswith("mt") else card["setup"]
    assert info["compiled"] and info["benchmark"] == benchmark
