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
import math
import os
import re
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path

import torch
import warp as wp

from ..engine.env import EnvConfig
from ..engine.model import SLOT_FIELDS, SLOT_KIND, PaddedSizes
from ..engine.terrain import TERRAIN_KINDS, make_bank
from ..grammar import load_grammar
from .design_ppo import DesignPPOConfig
from .ppo import PPOConfig
from .spaces import ObsSpec

PRESETS = Path(__file__).resolve().parent.parent / "assets" / "presets"


class ConfigError(ValueError):
    """An invalid configuration: unknown key, wrong type or impossible value."""


# RunConfig's auto/on/off settings ("auto": on for CUDA only, learn/coopt.py setting_on;
# act_graph and pack_attention never run elsewhere, learn/coopt.py cuda_opt_in; pack_tokens's
# auto is on everywhere; bf16_norms acts only where bf16 does).
SWITCHES = ("compile", "bf16", "tf32", "small_matmuls", "act_graph", "pack_attention", "pack_tokens",
            "bf16_norms")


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
    # (CUDA only), on (CUDA only; refused elsewhere), off
    act_graph: str = "auto"
    # Several envs to one attention sequence of the controller's encoder, so the GPU kernel's
    # tiles hold whole envs (learn/actor_critic.py: packed_attention): auto and on (CUDA only;
    # the CPU's plain maths would only do more work), off
    pack_attention: str = "auto"
    # PPO's update runs the controller's per-token layers on the real body tokens and dofs only,
    # packed into rows (learn/actor_critic.py: TokenPacking): auto and on (everywhere), off
    pack_tokens: str = "auto"
    # Wherever bf16 autocast runs, the controller's layer norms return bf16, so its tokens and
    # the encoder's residual stream are bf16 rather than float32 (learn/actor_critic.py:
    # LayerNorm): auto and on, off
    bf16_norms: str = "auto"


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


# ---- ranges -------------------------------------------------------------------------------
@dataclass(frozen=True)
class Limit:
    """The allowed values of a numeric setting: ``lo <= x <= hi``, or strict where ``*_open``."""

    lo: float = -math.inf
    hi: float = math.inf
    lo_open: bool = False
    hi_open: bool = False

    def contains(self, x) -> bool:
        above = x > self.lo if self.lo_open else x >= self.lo
        below = x < self.hi if self.hi_open else x <= self.hi
        return bool(above and below)

    def __str__(self) -> str:
        if self.hi == math.inf:
            return f"{'above' if self.lo_open else 'at least'} {_number(self.lo)}"
        return f"in {'(' if self.lo_open else '['}{_number(self.lo)}, {_number(self.hi)}{')' if self.hi_open else ']'}"


def _number(x: float) -> str:
    """A bound as people write it: 2**31 - 1, 2**53, 1e+06, 0.5."""
    for power in range(20, 64):
        if x in (2**power, 2**power - 1):
            return f"2**{power}" + (" - 1" if x % 2 else "")
    return str(int(x)) if float(x).is_integer() and abs(x) < 1e4 else f"{x:g}"


MAX_SEED = 2**31 - 1  # the env kernels take an int32 seed
MAX_COUNT = 2**53  # integers beyond this lose their value as float64 (and overflow int64 products)
MAX_WIDTH = 2**16  # network widths: far beyond any that fits a device
MAX_MAGNITUDE = 1e6  # reward weights and scales: larger ones overflow float32 returns
COUNT = Limit(1, MAX_COUNT)
NON_NEGATIVE_COUNT = Limit(0, MAX_COUNT)
SEED = Limit(0, MAX_SEED)
WIDTH = Limit(1, MAX_WIDTH)
POSITIVE = Limit(0, lo_open=True)
NON_NEGATIVE = Limit(0)
PROBABILITY = Limit(0, 1)
WEIGHT = Limit(-MAX_MAGNITUDE, MAX_MAGNITUDE)
LEARNING_RATE = Limit(0, 1, lo_open=True)

#: The range of every numeric setting, by dotted name (a tuple's items share its range; None,
#: where a setting allows it, means "off"). Every value must also be finite.
LIMITS: dict[str, Limit] = {
    "run.seed": SEED, "run.steps": COUNT, "run.checkpoint_every": COUNT, "run.keep_checkpoints": COUNT,
    "run.eval_episodes": COUNT, "run.host_workers": Limit(-1, 1024),
    "env.num_envs": COUNT, "env.terrain_count": Limit(1, 1024), "env.terrain_seed": SEED,
    "env.max_episode_steps": COUNT, "env.joint_position_noise": Limit(0, math.pi),
    "env.joint_velocity_noise": Limit(0, 100), "env.target_distance": Limit(0, 1e6, lo_open=True), "env.seed": SEED,
    "env.sim.control_dt": Limit(0, 1, lo_open=True), "env.sim.substeps": Limit(1, 1000),
    "env.sim.gravity": Limit(-1000, 1000), "env.sim.contact_stiffness": Limit(0, 1e9),
    "env.sim.contact_damping_ratio": Limit(0, 1e3), "env.sim.friction_stiffness": Limit(0, 1e9),
    "env.sim.friction_damping": Limit(0, 1e9), "env.sim.slip_velocity": Limit(0, 1e3, lo_open=True),
    "env.sim.terrain_friction": Limit(0, 100), "env.sim.limit_stiffness": Limit(0, 1e9),
    "env.sim.limit_damping": Limit(0, 1e9), "env.sim.sphere_spacing": Limit(0, 100, lo_open=True),
    **{f"env.reward.{k}": WEIGHT for k in ("progress", "alive", "upright", "heading", "action", "energy",
                                             "joint_limits", "death")},
    "env.reward.limit_fraction": Limit(0, 1, lo_open=True), "env.reward.termination_height": Limit(-100, 100),
    "env.reward.fall_depth": Limit(0, 1e3, lo_open=True),
    "ppo.num_steps": Limit(1, 2**20), "ppo.num_epochs": Limit(1, 1000), "ppo.minibatch_size": COUNT,
    "ppo.num_minibatches": COUNT, "ppo.learning_rate": LEARNING_RATE, "ppo.desired_kl": POSITIVE,
    "ppo.lr_factor": Limit(1, 100), "ppo.min_lr": LEARNING_RATE, "ppo.max_lr": LEARNING_RATE,
    "ppo.weight_decay": Limit(0, 1), "ppo.adam_eps": Limit(0, 1, lo_open=True), "ppo.gamma": PROBABILITY,
    "ppo.lam": PROBABILITY, "ppo.clip_param": POSITIVE, "ppo.value_loss_coef": Limit(0, MAX_MAGNITUDE),
    "ppo.entropy_coef": Limit(0, MAX_MAGNITUDE), "ppo.bounds_loss_coef": Limit(0, MAX_MAGNITUDE),
    "ppo.bounds_limit": POSITIVE, "ppo.max_grad_norm": POSITIVE, "ppo.reward_scale": Limit(0, MAX_MAGNITUDE, lo_open=True),
    "ppo.obs_clip": POSITIVE,
    "design.learning_rate": LEARNING_RATE, "design.num_epochs": Limit(1, 1000), "design.num_minibatches": COUNT,
    "design.clip_param": POSITIVE, "design.entropy_coef": Limit(0, MAX_MAGNITUDE), "design.max_grad_norm": POSITIVE,
    "design.weight_decay": Limit(0, 1), "design.adam_eps": Limit(0, 1, lo_open=True),
    "design.return_eps": Limit(0, 1, lo_open=True), "design.seed": SEED, "design.length_buckets": Limit(1, 1024),
    "coopt.t0": NON_NEGATIVE_COUNT, "coopt.resample_every": COUNT, "coopt.overlap_lead": COUNT, "coopt.design_batch": COUNT,
    "coopt.convergence_prob": Limit(0, 1, lo_open=True), "coopt.top_designs": COUNT,
    "model.embed_dim": WIDTH, "model.num_heads": WIDTH, "model.ff_dim": WIDTH, "model.num_layers": Limit(1, 256),
    "model.terrain_hidden": WIDTH, "model.head_hidden": WIDTH, "model.init_std": Limit(0, 100, lo_open=True),
    "model.design_d_model": WIDTH, "model.design_heads": WIDTH, "model.design_layers": Limit(1, 256),
    "baselines.candidates": COUNT, "baselines.ablation_fraction": Limit(0, 1, True, True),
    "baselines.ablation_screen": COUNT, "baselines.ablation_top": COUNT,
    "generalization.milestones": Limit(0, 1, lo_open=True), "generalization.designs": COUNT,
    "generalization.budget_fraction": Limit(0, 100, lo_open=True),
}


def numeric_fields(cfg, prefix: str = ""):
    """(dotted name, value) of every int, float or tuple-of-numbers setting of a config tree."""
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            yield from numeric_fields(value, f"{prefix}{f.name}.")
        elif isinstance(value, bool) or isinstance(value, (str, dict)):
            continue
        elif value is None or isinstance(value, (int, float)) or (
            isinstance(value, tuple) and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
        ):
            yield f"{prefix}{f.name}", value


def limit_problems(cfg) -> list[tuple[str, str]]:
    """(setting, what is wrong) for every numeric setting outside :data:`LIMITS` or not finite."""
    problems = []
    for name, value in numeric_fields(cfg):
        if value is None:
            continue
        limit = LIMITS[name]
        for v in value if isinstance(value, tuple) else (value,):
            if not math.isfinite(v):
                problems.append((name, f"must be a finite number, got {v}"))
            elif not limit.contains(v):
                problems.append((name, f"must be {limit}, got {v}"))
            else:
                continue
            break
    return problems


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
        """Raise ConfigError naming every setting out of its range (see :data:`LIMITS`) and every
        combination a later stage would reject, so a bad value fails here, not mid-run."""
        problems = [f"{name} {why}" for name, why in limit_problems(self)]
        if self.run.device not in ("auto", "cpu", "cuda") and not re.fullmatch(r"cuda:\d+", self.run.device):
            problems.append(f"run.device must be auto, cpu, cuda or cuda:N, got {self.run.device!r}")
        for name in SWITCHES:
            if getattr(self.run, name) not in ("auto", "on", "off"):
                problems.append(f"run.{name} must be auto, on or off, got {getattr(self.run, name)!r}")
        if self.coopt.overlap_resample not in ("auto", "on", "off"):
            problems.append(f"coopt.overlap_resample must be auto, on or off, got {self.coopt.overlap_resample!r}")
        if self.run.algorithm not in ALGORITHMS:
            problems.append(f"run.algorithm must be one of {', '.join(ALGORITHMS)}, got {self.run.algorithm!r}")
        b, m, ppo = self.baselines, self.model, self.ppo
        if b.ablation_top > b.ablation_screen:
            problems.append(f"baselines.ablation_top ({b.ablation_top}) is more than the screened designs "
                            f"(baselines.ablation_screen = {b.ablation_screen})")
        for heads, width in (("num_heads", "embed_dim"), ("design_heads", "design_d_model")):
            h, w = getattr(m, heads), getattr(m, width)
            if h >= 1 and w >= 1 and w % h:
                problems.append(f"model.{heads} ({h}) must divide model.{width} ({w})")
        if ppo.min_lr > ppo.max_lr:
            problems.append(f"ppo.min_lr ({ppo.min_lr}) is above ppo.max_lr ({ppo.max_lr})")
        per_iteration = ppo.num_steps * self.env.num_envs
        if self.run.steps < per_iteration:
            problems.append(f"run.steps ({self.run.steps}) is less than one iteration "
                            f"(ppo.num_steps x env.num_envs = {per_iteration})")
        minibatches = ppo.num_minibatches
        if minibatches is not None and minibatches >= 1 and per_iteration % minibatches:
            # The storage would drop the remainder of every epoch (or have empty minibatches).
            problems.append(f"ppo.num_minibatches ({minibatches}) must divide the samples of an iteration "
                            f"(ppo.num_steps x env.num_envs = {per_iteration})")
        for name in ("env", "ppo"):
            try:
                getattr(self, name).validate()
            except ValueError as e:
                problems.append(f"{name}: {e}")
        terrain = self.env.terrain
        if terrain.lower() not in TERRAIN_KINDS and not Path(terrain).is_file():
            problems.append(f"env.terrain: unknown terrain '{terrain}' (expected one of {', '.join(TERRAIN_KINDS)}, "
                            "or the path of a .npy or image heightfield)")
        if problems:
            raise ConfigError("; ".join(dict.fromkeys(problems)))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# ---- what only the machine can tell ---------------------------------------------------------
def validate_runtime(cfg: TrainConfig) -> None:
    """The checks :meth:`TrainConfig.validate` cannot make from the values alone: the grammar
    loads and is bounded, the device exists, the terrain builds (a heightfield file within
    its size limit) and ``env.num_envs`` fits the device's memory. Raises ConfigError,
    GrammarError or TerrainError, each one line; writes nothing, so it suits ``--dry-run``
    and the start of a run alike."""
    grammar = load_grammar(cfg.grammar)
    if grammar.max_depth is None:
        raise ConfigError(f"grammar '{grammar.name}' ({grammar.path}) can recurse without bound, so its designs have "
                          "no largest size to pad the envs to; set [grammar] max_depth")
    device = check_device(cfg.run.device)
    env = cfg.env
    make_bank(env.terrain, env.terrain_count, seed=env.terrain_seed, **env.terrain_params)
    sizes = PaddedSizes.for_grammar(grammar, env.sim.sphere_spacing)
    per_env = bytes_per_env(sizes, cfg)
    memory = device_memory(device)
    if per_env * env.num_envs > memory:
        raise ConfigError(
            f"env.num_envs = {env.num_envs:,} needs at least {per_env * env.num_envs / 2**30:,.1f} GiB "
            f"({per_env / 2**10:,.0f} KiB per env for grammar '{grammar.name}' and ppo.num_steps = {cfg.ppo.num_steps}), "
            f"more than the {memory / 2**30:,.1f} GiB of {device}; at most {memory // per_env:,} envs fit")


def check_device(name: str) -> torch.device:
    """The torch device of a run.device value; one that this machine lacks is a ConfigError."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ConfigError(f"run.device = {name}, but torch sees no CUDA device on this machine (use --device cpu)")
        index = int(name.split(":")[1]) if ":" in name else torch.cuda.current_device()
        if index >= torch.cuda.device_count():
            raise ConfigError(f"run.device = {name}, but this machine has {torch.cuda.device_count()} CUDA device(s)")
        return torch.device("cuda", index)
    return torch.device("cpu")


def device_memory(device: torch.device) -> int:
    """Bytes of memory of a device: a GPU's own, or the host's physical memory."""
    if device.type == "cuda":
        return torch.cuda.get_device_properties(device).total_memory
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def bytes_per_env(sizes: PaddedSizes, cfg: TrainConfig) -> int:
    """A lower bound on the device memory one env takes: its packed model (engine/model.py),
    twice that again for the simulator's state, and its share of the rollout storage
    (learn/storage.py: ``ppo.num_steps`` observations padded to ``sizes``, with actions,
    means, stds and six scalars). Network activations come on top."""
    slots = {"links": sizes.links, "bodies": sizes.bodies, "geoms": sizes.geoms, "spheres": sizes.spheres}
    model = sum(slots[SLOT_KIND[name]] * wp.types.type_size_in_bytes(dtype) for name, (dtype, _, _) in SLOT_FIELDS.items())
    spec = ObsSpec()
    B, G, D = sizes.bodies, sizes.geoms, max(sizes.dofs, 1)
    features = B * spec.body_dim + G * spec.geom_dim + D * spec.dof_dim + spec.global_dim + spec.terrain_dim
    structure = 0 if cfg.ppo.freeze_structure else (B + G + D) * (8 + 1)  # int64 indices and bool masks
    step = 4 * (features + 3 * D + 6) + structure
    return 3 * model + cfg.ppo.num_steps * step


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
    except UnicodeDecodeError as e:  # TOML is UTF-8; tomllib decodes before it parses
        raise ConfigError(f"config file {path} is not UTF-8 text (byte {e.start}): TOML files must be UTF-8") from None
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
    """``set_dotted(d, "env.sim.substeps", 8)`` -> d["env"]["sim"]["substeps"] = 8.

    The name is checked against the :class:`TrainConfig` tree as it is set, so a section given
    a value (``run=5``) is reported as itself, not as the next ``--set`` that runs into it."""
    keys = dotted.split(".")
    if not all(keys):
        raise ConfigError(f"'{dotted}' is not a setting name (sections and settings joined by single dots)")
    section: type | None = TrainConfig  # the dataclass of keys[:i]; None inside a table or an unknown key
    for i, k in enumerate(keys):
        here = ".".join(keys[: i + 1])
        hint = typing.get_type_hints(section).get(k) if section is not None else None
        is_section = hint is not None and dataclasses.is_dataclass(hint)
        if i == len(keys) - 1:
            if is_section:
                inside = ", ".join(typing.get_type_hints(hint))
                raise ConfigError(f"'{here}' is a section, not a setting: set one of its keys ({inside}) as {here}.KEY=VALUE")
        elif hint is not None and not is_section and typing.get_origin(hint) is not dict and hint is not dict:
            raise ConfigError(f"'{dotted}': '{here}' is a setting, not a section")
        section = hint if is_section else None
    for k in keys[:-1]:
        data = data.setdefault(k, {})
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
