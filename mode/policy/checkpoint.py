"""Policy checkpoints on disk: config.json + model.safetensors + normalization.safetensors.

A folder in LeRobot's layout, saved by the lerobot_policy_mode plugin (config.json with "type":
"mode" and mode's config in "mode_config_json"; one model.safetensors whose "mode." entries are
the policy's weights and "norm." entries its statistics), reads as well. Each file is written
atomically; reading never executes code from the directory (JSON and
safetensors only) and names the file and the problem when one is missing, corrupt or made for
another architecture.
"""

from __future__ import annotations

import json
from pathlib import Path

from torch import Tensor

from ..data.normalize import NormStats
from ..utils.atomic import atomic_write
from .config import FORMAT_VERSION, PolicyConfig

FILES = ("config.json", "model.safetensors", "normalization.safetensors")
LEROBOT_SEP = "__"          # the plugin's "." in statistics names (buffer names hold no dots)


def lerobot_stat_names(stats: NormStats) -> dict[str, Tensor]:
    """Statistics under the names the plugin's buffers (and model.safetensors' "norm." entries)
    use: "." written as LEROBOT_SEP."""
    out = {}
    for name, t in stats.to_tensors().items():
        if LEROBOT_SEP in name:
            raise ValueError(f"statistics name {name!r} contains {LEROBOT_SEP!r}")
        out[name.replace(".", LEROBOT_SEP)] = t
    return out


def stats_from_lerobot_names(tensors: dict[str, Tensor]) -> NormStats:
    """The inverse of lerobot_stat_names."""
    return NormStats.from_tensors({k.replace(LEROBOT_SEP, "."): v.cpu() for k, v in tensors.items()})


class CheckpointError(ValueError):
    """A policy directory that is missing files, corrupt, or made for another architecture."""


def write_checkpoint(directory: str | Path, config: PolicyConfig, stats: NormStats,
                     weights: dict[str, Tensor]) -> None:
    """Write the three files of a policy directory, each atomically."""
    from safetensors.torch import save_file
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    weights = {k: v.detach().cpu().contiguous() for k, v in weights.items()}   # any device
    atomic_write(directory / "model.safetensors",
                 lambda p: save_file(weights, str(p), metadata={"format": "pt"}))
    atomic_write(directory / "normalization.safetensors",
                 lambda p: save_file(stats.to_tensors(), str(p)))
    atomic_write(directory / "config.json",
                 lambda p: p.write_text(json.dumps(config.to_dict(), indent=2) + "\n"))


def read_checkpoint(directory: str | Path) -> tuple[PolicyConfig, NormStats, dict[str, Tensor]]:
    """(config, stats, weights) of a policy directory; CheckpointError naming the problem."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file
    directory = Path(directory)
    if not (directory / "config.json").is_file():
        raise CheckpointError(f"{directory}: missing config.json")
    try:
        raw = json.loads((directory / "config.json").read_text())
    except json.JSONDecodeError as err:
        raise CheckpointError(f"{directory}/config.json: invalid JSON ({err})") from None
    if isinstance(raw, dict) and "type" in raw:
        return read_lerobot_checkpoint(directory, raw)
    for name in FILES:
        if not (directory / name).is_file():
            raise CheckpointError(f"{directory}: missing {name}")
    if raw.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{directory}: format_version {raw.get('format_version')!r}, "
                              f"this mode reads {FORMAT_VERSION}")
    try:
        config = PolicyConfig.from_dict(raw)
        stats = NormStats.from_tensors(load_file(str(directory / "normalization.safetensors")))
        weights = load_file(str(directory / "model.safetensors"))
    except (SafetensorError, OSError) as err:
        raise CheckpointError(f"{directory}: corrupt or truncated file ({err})") from None
    except ValueError as err:
        raise CheckpointError(f"{directory}: {err}") from None
    return config, stats, weights


def check_weights(directory: str | Path, expected: dict[str, Tensor],
                  weights: dict[str, Tensor]) -> None:
    """Refuse weights whose names or shapes differ from the policy the config builds."""
    missing = sorted(set(expected) - set(weights))
    unexpected = sorted(set(weights) - set(expected))
    wrong = sorted(k for k in set(expected) & set(weights)
                   if expected[k].shape != weights[k].shape)
    if missing or unexpected or wrong:
        raise CheckpointError(f"{directory}: weights do not match the config (missing "
                              f"{missing[:5]}, unexpected {unexpected[:5]}, wrong shape "
                              f"{wrong[:5]})")


def read_lerobot_checkpoint(directory: Path, raw: dict) -> tuple[PolicyConfig, NormStats,
                                                                 dict[str, Tensor]]:
    """(config, stats, weights) of a folder the LeRobot plugin saved (see the module docstring)."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file
    if raw["type"] != "mode" or not raw.get("mode_config_json"):
        raise CheckpointError(f"{directory}: a LeRobot policy of type {raw['type']!r}, not one "
                              "saved by lerobot_policy_mode (type 'mode' with mode_config_json)")
    if not (directory / "model.safetensors").is_file():
        raise CheckpointError(f"{directory}: missing model.safetensors")
    try:
        config = PolicyConfig.from_dict(json.loads(raw["mode_config_json"]))
        tensors = load_file(str(directory / "model.safetensors"))
        stats = stats_from_lerobot_names({k[len("norm."):]: v for k, v in tensors.items()
                                          if k.startswith("norm.")})
    except (SafetensorError, OSError) as err:
        raise CheckpointError(f"{directory}: corrupt or truncated file ({err})") from None
    except ValueError as err:
        raise CheckpointError(f"{directory}: {err}") from None
    weights = {k[len("mode."):]: v for k, v in tensors.items() if k.startswith("mode.")}
    return config, stats, weights
