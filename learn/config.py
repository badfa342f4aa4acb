"""Training configuration: dataclasses, TOML files, presets and command-line overrides.

A config is a :class:`TrainConfig` tree. Files are TOML with one table per section::

    grammar = "hexapod"
    [run]
    steps = 50_000_000
    [env]
    terrain = "gaps"
    num_envs = 4096
    [env.sim]
    substeps = 4
    [ppo]
    learning_rate = 3e-4

Presets are TOML files shipped in ``nlimb/assets/presets``. Precedence, lowest first: the
dataclass defaults, the preset, ``--config FILE``, then command-line overrides.
"""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path

from ..engine.env import EnvConfig
from .design_ppo import DesignPPOConfig
from .ppo import PPOConfig

PRESETS = Path(__file__).resolve().parent.parent / "assets" / "presets"


class ConfigError(ValueError):
    """An invalid configuration: unknown key, wrong type or impossible value."""


# RunConfig's auto/on/off settings ("auto": on for CUDA only, learn/coopt.py setting_on).
SWITCHES = ("compile", "bf16", "tf32", "small_matmuls")


@dataclass
class RunConfig:
    out: str = "runs/nlimb"  # run folder
    seed: int = 0
    device: str = "auto"  # auto: CUDA if present, else CPU
    steps: int = 400_000  # budget in env steps (all envs, all phases)
    checkpoint_every: int = 1  # iterations between checkpoints: a kill loses at most this many
    keep_checkpoints: int = 2
    compile: str = "auto"  # torch.compile the policy: auto (CUDA only), on, off
    bf16: str = "auto"  # bf16 autocast for the policy: auto (CUDA only), on, off
    tf32: str = "auto"  # TF32 tensor cores for the float32 matmuls autocast leaves: auto (CUDA only), on, off
    # torch.compile: tiny batched matmuls as fused reductions rather than cuBLAS calls (slower
    # for the reference network; on CUDA its attention is one fused kernel): auto (CUDA only), on, off
    small_matmuls: str = "off"
    progress: bool = True
    eval_episodes: int = 4  # episodes of the best design for the final gait and summary
    algorithm: str = "nlimb"  # nlimb, or a baseline of the paper: random-search, ablation
    # Processes that build and pack resampled designs (nlimb/workers.py); -1: under nlimb-train,
    # one per spare CPU core, at most 8, with 1024 envs or more; 0: none. A script that sets it
    # needs an `if __name__ == "__main__":` guard (workers are spawned).
    host_workers: int = -1
    # The rollout's act() forward as CUDA graphs (torch.compile mode="reduce-overhead"): auto
    # (off for now), on (CUDA only), off
    act_graph: str = "auto"


@dataclass
class ModelConfig:
    embed_dim: int = 64
    num_heads: int = 4
    ff_dim: int = 512
    num_layers: int = 1
    terrain_hidden: int = 256
    head_hidden: int = 256
    init_std: float = 1.0
    design_d_model: int = 64
    design_heads: int = 4
    design_layers: int = 1


@dataclass
class CoOptConfig:
    """Algorithm 1's schedule (reference: resample every ~3000 steps per env; design updates
    after T0, every 4096 designs)."""

    t0: int = 100_000  # env steps before the design distribution starts to update
    resample_every: int = 3072  # control steps per env between design resamples
    design_batch: int = 4096  # designs (with their returns) per design-distribution update
    convergence_prob: float = 0.9  # stop when the most likely design is this probable
    top_designs: int = 5  # reported in the summary
    # Build the next designs on the host workers while the controller trains (learn/coopt.py
    # says how it moves the schedule): auto (when there are host workers), on, off. Off, too,
    # with resample_every under overlap_lead + 1 iterations.
    overlap_resample: str = "auto"
    overlap_lead: int = 1  # iterations the build has: designs retire this many before the resample


@dataclass
class BaselineConfig:
    """The paper's comparisons (V-B), with the same budget run.steps as N-LIMB (learn/baselines.py)."""

    candidates: int = 8  # random search: designs from the initial distribution, each trained separately
    ablation_fraction: float = 0.5  # ablation: share of the budget for the universal controller
    ablation_screen: int = 256  # ablation: random designs it then evaluates, one episode each
    ablation_top: int = 4  # ablation: best screened designs, fine-tuned separately with the rest


@dataclass
class GeneralizationConfig:
    """The generalisation study (paper V-D): the universal controller against separate ones."""

    # Fractions of run.steps where nlimb-train keeps a checkpoint for the study (and one at T0);
    # they live beside the rolling checkpoints and are never pruned.
    milestones: tuple[float, ...] = (0.05, 0.25, 0.5, 1.0)
    designs: int = 8  # designs from the initial distribution, each given its own controller
    budget_fraction: float = 0.1  # env steps of each separate controller, as a fraction of run.steps


ALGORITHMS = ("nlimb", "random-search", "ablation")


@dataclass
class TrainConfig:
    grammar: str = "hexapod"
    run: RunConfig = field(default_factory=RunConfig)
    env: EnvConfig = field(default_factory=EnvConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    design: DesignPPOConfig = field(default_factory=DesignPPOConfig)
    coopt: CoOptConfig = field(default_factory=CoOptConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    baselines: BaselineConfig = field(default_factory=BaselineConfig)
    generalization: GeneralizationConfig = field(default_factory=GeneralizationConfig)

    def validate(self) -> None:
        problems = []
        if self.run.steps <= 0:
            problems.append(f"run.steps must be positive, got {self.run.steps}")
        if self.run.device not in ("auto", "cpu", "cuda") and not self.run.device.startswith("cuda:"):
            problems.append(f"run.device must be auto, cpu or cuda, got {self.run.device!r}")
        for name in SWITCHES:
            if getattr(self.run, name) not in ("auto", "on", "off"):
                problems.append(f"run.{name} must be auto, on or off, got {getattr(self.run, name)!r}")
        for name, value in (("run.act_graph", self.run.act_graph),
                            ("coopt.overlap_resample", self.coopt.overlap_resample)):
            if value not in ("auto", "on", "off"):
                problems.append(f"{name} must be auto, on or off, got {value!r}")
        if self.run.host_workers < -1:
            problems.append(f"run.host_workers must be -1 (auto), 0 or a number of processes, got {self.run.host_workers}")
        if self.run.algorithm not in ALGORITHMS:
            problems.append(f"run.algorithm must be one of {', '.join(ALGORITHMS)}, got {self.run.algorithm!r}")
        b, g = self.baselines, self.generalization
        for name, value in (("baselines.candidates", b.candidates), ("baselines.ablation_screen", b.ablation_screen),
                            ("baselines.ablation_top", b.ablation_top), ("generalization.designs", g.designs)):
            if value < 1:
                problems.append(f"{name} must be positive, got {value}")
        if b.ablation_top > b.ablation_screen:
            problems.append(f"baselines.ablation_top ({b.ablation_top}) is more than the screened designs "
                            f"(baselines.ablation_screen = {b.ablation_screen})")
        if not 0 < b.ablation_fraction < 1:
            problems.append(f"baselines.ablation_fraction must be in (0, 1), got {b.ablation_fraction}")
        if not all(0 < f <= 1 for f in g.milestones):
            problems.append(f"generalization.milestones must be fractions in (0, 1], got {list(g.milestones)}")
        if g.budget_fraction <= 0:
            problems.append(f"generalization.budget_fraction must be positive, got {g.budget_fraction}")
        if self.coopt.t0 < 0:
            problems.append(f"coopt.t0 must not be negative, got {self.coopt.t0}")
        if self.coopt.resample_every < 1:
            problems.append(f"coopt.resample_every must be positive, got {self.coopt.resample_every}")
        if self.coopt.overlap_lead < 1:
            problems.append(f"coopt.overlap_lead must be positive, got {self.coopt.overlap_lead}")
        if self.coopt.design_batch < 1:
            problems.append(f"coopt.design_batch must be positive, got {self.coopt.design_batch}")
        if not 0 < self.coopt.convergence_prob <= 1:
            problems.append(f"coopt.convergence_prob must be in (0, 1], got {self.coopt.convergence_prob}")
        if self.ppo.num_steps < 1:
            problems.append(f"ppo.num_steps must be positive, got {self.ppo.num_steps}")
        per_iteration = self.ppo.num_steps * self.env.num_envs
        if self.run.steps < per_iteration:
            problems.append(f"run.steps ({self.run.steps}) is less than one iteration "
                            f"(ppo.num_steps x env.num_envs = {per_iteration})")
        for name in ("env", "ppo"):
            try:
                getattr(self, name).validate()
            except ValueError as e:
                problems.append(f"{name}: {e}")
        from ..engine.terrain import TERRAIN_KINDS

        terrain = self.env.terrain
        if terrain.lower() not in TERRAIN_KINDS and not Path(terrain).is_file():
            problems.append(f"env.terrain: unknown terrain '{terrain}' (expected one of {', '.join(TERRAIN_KINDS)}, "
                            "or the path of a .npy or image heightfield)")
        if problems:
            raise ConfigError("; ".join(problems))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# ---- loading and overriding ------------------------------------------------------------------
def _coerce(value, annotation, where: str):
    """Check/convert a TOML or command-line value to the field's annotated type."""
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, where)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0] if errors else f"{where}: bad value {value!r}")
    if annotation is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no", "on", "off"):
            return value.lower() in ("true", "1", "yes", "on")
        raise ConfigError(f"{where} must be true or false, got {value!r}")
    if annotation is int:
        if isinstance(value, bool):
            raise ConfigError(f"{where} must be an integer, got {value!r}")
        if isinstance(value, int):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        if isinstance(value, str):
            try:
                number = float(value.replace("_", ""))  # accepts 5e7 and 50_000_000
            except ValueError:
                number = None
            if number is not None and number.is_integer():
                return int(number)
        raise ConfigError(f"{where} must be an integer, got {value!r}")
    if annotation is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):
            try:
                return float(value)
            except ValueError:
                pass
        raise ConfigError(f"{where} must be a number, got {value!r}")
    if annotation is str:
        if isinstance(value, str):
            return value
        raise ConfigError(f"{where} must be a string, got {value!r}")
    if origin is tuple:
        if isinstance(value, str):
            value = [v for v in value.split(",") if v]
        if len(args) == 2 and args[1] is Ellipsis:  # tuple[X, ...]: any length
            if not isinstance(value, (list, tuple)):
                raise ConfigError(f"{where} must be a list, got {value!r}")
            return tuple(_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if not isinstance(value, (list, tuple)) or len(value) != len(args):
            raise ConfigError(f"{where} must be a list of {len(args)} values, got {value!r}")
        return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if origin is dict or annotation is dict:
        if isinstance(value, dict):
            return dict(value)
        raise ConfigError(f"{where} must be a table, got {value!r}")
    return value


def apply_dict(cfg, data: dict, where: str = "") -> None:
    """Set fields of a dataclass tree from a nested dict, checking names and types."""
    hints = typing.get_type_hints(type(cfg))
    names = {f.name for f in dataclasses.fields(cfg)}
    for key, value in data.items():
        path = f"{where}{key}"
        if key not in names:
            raise ConfigError(f"unknown key '{path}' (known in {where.rstrip('.') or 'the top level'}: {', '.join(sorted(names))})")
        current = getattr(cfg, key)
        if dataclasses.is_dataclass(current):
            if not isinstance(value, dict):
                raise ConfigError(f"'{path}' is a section; give a table, not {value!r}")
            apply_dict(current, value, f"{path}.")
        else:
            setattr(cfg, key, _coerce(value, hints[key], path))


def load_toml(path: str | Path) -> dict:
    path = Path(path)
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {path}") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"config file {path} is not valid TOML: {e}") from None
    except OSError as e:
        raise ConfigError(f"cannot read config file {path}: {e.strerror}") from None


def preset_names() -> list[str]:
    return sorted(p.stem for p in PRESETS.glob("*.toml"))


def load_preset(name: str) -> dict:
    path = PRESETS / f"{name}.toml"
    if not path.exists():
        raise ConfigError(f"unknown preset '{name}' (known: {', '.join(preset_names())})")
    return load_toml(path)


def set_dotted(data: dict, dotted: str, value) -> None:
    """``set_dotted(d, "env.sim.substeps", 8)`` -> d["env"]["sim"]["substeps"] = 8."""
    keys = dotted.split(".")
    for k in keys[:-1]:
        data = data.setdefault(k, {})
        if not isinstance(data, dict):
            raise ConfigError(f"'{dotted}': '{k}' is not a section")
    data[keys[-1]] = value


def build_config(preset: str | None = None, files=(), overrides: dict | None = None) -> TrainConfig:
    """Defaults <- preset <- config files <- overrides (a nested dict), then validated."""
    cfg = TrainConfig()
    if preset:
        apply_dict(cfg, load_preset(preset))
    for f in files:
        try:
            apply_dict(cfg, load_toml(f))
        except ConfigError as e:
            raise ConfigError(f"{f}: {e}") from None
    if overrides:
        apply_dict(cfg, overrides)
    cfg.validate()
    return cfg


def to_toml(cfg: TrainConfig) -> str:
    """The resolved config as TOML (saved in the run folder)."""
    lines: list[str] = []

    def fmt(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(fmt(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{" + ", ".join(f"{k} = {fmt(x)}" for k, x in v.items()) + "}"
        if v is None:
            return '"none"'
        return repr(v)

    def emit(obj, prefix):
        scalars = [(f.name, getattr(obj, f.name)) for f in dataclasses.fields(obj) if not dataclasses.is_dataclass(getattr(obj, f.name))]
        if prefix:
            lines.append(f"\n[{prefix}]")
        for k, v in scalars:
            if v is not None:
                lines.append(f"{k} = {fmt(v)}")
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            if dataclasses.is_dataclass(v):
                emit(v, f"{prefix}.{f.name}" if prefix else f.name)

    emit(cfg, "")
    return "\n".join(lines).lstrip() + "\n"
