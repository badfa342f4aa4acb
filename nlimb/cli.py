"""The ``nlimb`` command line: count, sample, inspect, export, view and evaluate robot designs.

Bad input (a missing or corrupt file, an invalid grammar, an unknown grammar name) is reported as
one line, ``nlimb: error: <message>``, with exit status 2; a feature whose optional dependency is
missing exits with status 1. Usage mistakes get argparse's usage message, also with status 2.
"""

from __future__ import annotations

import argparse
import importlib
import math
import os
import signal
import sys
import textwrap
import time
from pathlib import Path

import numpy as np

from . import __version__
from .files import write_atomic
from .grammar import Design, GrammarError, load_grammar

BAD_INPUT, MISSING_FEATURE = 2, 1
USD_SUFFIXES = (".usda", ".usd", ".usdc")


class CommandError(Exception):
    """A problem this command line reports as one line, with its exit status."""

    def __init__(self, message: str, status: int = BAD_INPUT):
        super().__init__(message)
        self.status = status


# ---- subcommands ------------------------------------------------------------------------
def cmd_count(args) -> int:
    grammar = load_grammar(args.grammar)
    count = grammar.count()
    print(f"grammar  {grammar.name} ({grammar.path})")
    if count == math.inf:
        print("designs  infinitely many (the grammar recurses and sets no [grammar] max_depth)")
        return 0
    print(f"designs  {designs_line(grammar, count)}")
    for label, sizes in (("largest", grammar.max_sizes), ("smallest", grammar.min_sizes)):
        print(f"{label:<8} {sizes.bodies} bodies, {sizes.joints} joints, {sizes.dofs} dofs, {sizes.geoms} geoms")
    return 0


def designs_line(grammar, derivations: int) -> str:
    """The design count, and where the grammar is ambiguous (a design with two derivations),
    what that changes: count() counts derivations."""
    a = grammar.ambiguity
    if a.status == "unambiguous":
        return format_count(derivations)
    if a.status == "ambiguous":
        designs = format_count(a.designs) if a.designs is not None else "fewer (too many to count exactly)"
        return (f"{designs}, from {format_count(derivations)} derivations: the grammar is ambiguous ({a.reason}); "
                "uniform sampling is refused")
    return f"{format_count(derivations)} derivations, maybe fewer designs: {a.reason}"


def format_count(n: int) -> str:
    """All the digits of ``n``, or for one too long to print (Python converts at most 4300 digits
    of an int to text) its first five and its number of digits."""
    if n.bit_length() <= 14_000:  # 14,000 bits: at most 4,215 digits
        return str(n)
    exponent = int((n.bit_length() - 1) * math.log10(2))  # the true one, or one less
    lead = n // 10 ** (exponent - 4)
    if lead >= 10**5:
        exponent, lead = exponent + 1, lead // 10
    digits = str(lead)
    return f"{digits[0]}.{digits[1:]}e+{exponent} ({exponent + 1:,} digits)"


def cmd_sample(args) -> int:
    grammar = load_grammar(args.grammar)
    # One generator for the whole run, so --n 10 starts with the same designs as --n 5.
    rng = np.random.default_rng(args.seed)
    if args.mode == "uniform" and grammar.max_depth is not None and grammar.ambiguity.status == "unknown":
        print(f"nlimb: warning: uniform over derivations, which may not be uniform over designs: {grammar.ambiguity.reason}",
              file=sys.stderr)
    for _ in range(args.n):
        design = grammar.sample(rng=rng, mode=args.mode)
        if args.out is not None:
            write_atomic(args.out / f"{design.id}.json", design.to_json())
        print(f"{design.id}  {design.describe()}")
    return 0


def load_design(args) -> Design:
    grammar = load_grammar(args.grammar) if args.grammar else None
    return Design.load(args.design, grammar=grammar)


def cmd_show(args) -> int:
    print(summary(load_design(args)))
    return 0


def summary(design: Design) -> str:
    """A readable description of a design: totals, then one row per body and per hinge."""
    m = design.morphology
    grammar = f"grammar {design.grammar_name}" if design.grammar_name else "no grammar recorded"
    lines = [
        f"design {design.id} ({grammar})",
        f"{m.num_bodies} bodies, {m.num_joints} joints, {m.num_dofs} dofs, {m.num_geoms} capsules; "
        f"total mass {m.total_mass:.3f} kg; rest root height {m.rest_root_height:.3f} m",
        "",
        f"{'body':>4}  {'parent':>6}  {'part':<18} {'mass kg':>8}  {'joint to parent':<18} {'mount':<14} {'dofs':>4}",
    ]
    for b in range(m.num_bodies):
        parent = "-" if m.body_parent[b] < 0 else str(m.body_parent[b])
        mount = (m.body_mount[b] + (" (mirror)" if m.body_mirrored[b] else "")) or "-"
        lines.append(
            f"{b:>4}  {parent:>6}  {m.body_part[b]:<18} {m.body_mass[b]:>8.3f}  {m.body_joint[b] or '-':<18} {mount:<14} "
            f"{len(m.body_dofs(b)):>4}"
        )
    if m.num_dofs:
        lines += ["", f"{'dof':>4}  {'body':>4}  {'axis (body frame)':<22} {'limits deg':<16} {'gear N m':>8}"]
        for d in range(m.num_dofs):
            axis = "(" + ", ".join(f"{a:+.2f}" for a in m.dof_axis[d]) + ")"
            limits = f"{math.degrees(m.dof_lower[d]):.0f} .. {math.degrees(m.dof_upper[d]):.0f}"
            lines.append(f"{d:>4}  {m.dof_body[d]:>4}  {axis:<22} {limits:<16} {m.dof_gear[d]:>8.1f}")
    return "\n".join(lines)


def import_engine(what: str, module: str, names: tuple[str, ...]):
    """Import engine functions only when a command needs them: they pull in USD and meshcat."""
    try:
        mod = importlib.import_module(module)
        return [getattr(mod, n) for n in names]
    except (ImportError, AttributeError) as e:
        raise CommandError(f"{what} is not available in this installation: {e}", MISSING_FEATURE) from None


def cmd_export(args) -> int:
    if args.usd is None and args.html is None and args.mjcf is None and args.urdf is None:
        raise CommandError("nothing to export: give --usd OUT.usda, --html OUT.html, --mjcf OUT.xml and/or --urdf OUT.urdf")
    if args.usd is not None and args.usd.suffix.lower() not in USD_SUFFIXES:
        raise CommandError(f"{args.usd}: a USD file must end in {', '.join(USD_SUFFIXES)}")
    for path, suffix in ((args.mjcf, ".xml"), (args.urdf, ".urdf")):
        if path is not None and path.suffix.lower() != suffix:
            raise CommandError(f"{path}: an {'MJCF' if suffix == '.xml' else 'URDF'} file must end in {suffix}")
    design = load_design(args)
    if args.usd is not None:
        (export_usd,) = import_engine("USD export", "nlimb.engine", ("export_usd",))
        print(f"wrote {export_usd(design, args.usd)}")
    if args.mjcf is not None:
        (export_mjcf,) = import_engine("MJCF export", "nlimb.engine.mjcf", ("export_mjcf",))
        print(f"wrote {export_mjcf(design, args.mjcf)}")
    if args.urdf is not None:
        (export_urdf,) = import_engine("URDF export", "nlimb.engine.urdf", ("export_urdf",))
        print(f"wrote {export_urdf(design, args.urdf)}")
    if args.html is not None:
        (write_html,) = import_engine("the HTML viewer", "nlimb.engine.viewer", ("write_html",))
        print(f"wrote {write_html(design, args.html)}")
    return 0


def cmd_view(args) -> int:
    design = load_design(args)
    show, close = import_engine("the meshcat viewer", "nlimb.engine.viewer", ("show", "close"))
    # SIGTERM ends the viewer as Ctrl-C does, so our meshcat server goes with it either way.
    previous = signal.signal(signal.SIGTERM, _interrupt)
    vis = None
    try:
        vis = show(design, zmq_url=args.zmq_url, open_browser=args.open)
        print(f"showing {design.id} at {vis.url()}", flush=True)
        if args.zmq_url is not None:
            return 0  # the scene lives on in that server
        # Our meshcat server dies with this process: keep it up until the user is done.
        print("press Ctrl-C to stop the viewer", flush=True)
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        return 0
    finally:
        if vis is not None and args.zmq_url is None:  # a server given by --zmq-url is not ours to close
            close(vis)
        signal.signal(signal.SIGTERM, previous)


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def cmd_evaluate(args) -> int:
    from .threads import configure_threads  # imports torch: only the commands that run a controller need it

    configure_threads()
    load_run, evaluate_designs = import_engine("evaluation", "nlimb.learn.evaluate", ("load_run", "evaluate_designs"))
    import warp

    warp.config.log_level = warp.LOG_WARNING  # no banner or kernel-cache lines among the results on stdout
    from .engine.model import PaddedSizes
    from .engine.terrain import TerrainError, make_bank
    from .learn.checkpoint import CheckpointError
    from .learn.config import ConfigError

    try:
        cfg, ppo, state, device = load_run(args.run_dir, args.device)
        env = cfg.env
        if args.terrain is not None:
            env.terrain = args.terrain
        terrain = make_bank(env.terrain, env.terrain_count, seed=env.terrain_seed, **env.terrain_params)[0]
    except (CheckpointError, ConfigError, TerrainError) as e:
        raise CommandError(str(e)) from None
    grammar = load_grammar(cfg.grammar)
    if args.design is not None:
        designs = [Design.load(args.design)]
    else:
        rng = np.random.default_rng(args.seed)
        designs = [grammar.sample(rng=rng, mode="rules") for _ in range(args.sample)]
    # The controller's network is padded to the run grammar's largest design.
    sizes = PaddedSizes.for_grammar(grammar, env.sim.sphere_spacing)
    for design in designs:
        need = PaddedSizes.for_designs([design], env.sim.sphere_spacing)
        too_big = [f"{getattr(need, k)} {k}" for k in ("bodies", "dofs", "geoms", "spheres") if getattr(need, k) > getattr(sizes, k)]
        if too_big:
            raise CommandError(f"design {design.id} has {', '.join(too_big)}: more than the largest design of the run's "
                               f"grammar '{cfg.grammar}', which its controller is built for")
    mismatch = grammar_mismatch(designs[0], grammar) if args.design is not None else None
    if mismatch:  # after every error: bad input stays one line
        print(f"nlimb: warning: {args.design}: {mismatch}; the run's controller was trained on that grammar's designs",
              file=sys.stderr)
    episodes = args.episodes or cfg.run.eval_episodes
    if "ledger" in state:  # a baseline run: its controller is the best candidate's
        trained = f"controller of its best candidate, {state['ledger']['best']}"
    else:
        trained = f"controller after {state['counters']['env_steps']:,} env steps"
    print(f"run {args.run_dir} ({Path(state['path']).name}): {trained}; terrain {env.terrain}; "
          f"{episodes} deterministic episode{'s' * (episodes > 1)} per design")
    returns, _ = evaluate_designs(ppo, grammar, designs, env, device=device, episodes=episodes, sizes=sizes)
    for design, r in zip(designs, returns):
        print(f"{design.id}  return {r.mean():.3f} ± {r.std():.3f}  {design.describe()}")
    best = int(np.argmax(returns.mean(axis=1)))
    if len(designs) > 1:
        print(f"best: {designs[best].id}  return {returns[best].mean():.3f}")
    if args.html is not None:
        (write_html,) = import_engine("the HTML viewer", "nlimb.engine.viewer", ("write_html",))
        _, trajectory = evaluate_designs(ppo, grammar, [designs[best]], env, device=device, episodes=1, record=0,
                                         sizes=sizes)
        print(f"wrote {write_html(designs[best], args.html, trajectory=trajectory, terrain=terrain)} "
              f"(gait of {designs[best].id})")
    return 0


def grammar_mismatch(design: Design, grammar) -> str | None:
    """Why ``design`` may not be one of ``grammar``'s (None if its fingerprint says it is)."""
    if design.grammar_fingerprint is None:
        return f"design {design.id} records no grammar fingerprint, so it may not be from grammar '{grammar.name}'"
    if design.grammar_fingerprint != grammar.fingerprint:
        return (f"design {design.id} is from grammar '{design.grammar_name}' (fingerprint {design.grammar_fingerprint}), "
                f"not the run's grammar '{grammar.name}' (fingerprint {grammar.fingerprint})")
    return None


# ---- argument parsing -------------------------------------------------------------------
def positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def seed_int(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must not be negative, got {value}")
    return value


GRAMMAR_HELP = "a built-in grammar name or a grammar .toml file (default: %(default)s)"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="nlimb",
        description="Robot designs from N-LIMB graph grammars: count, sample, inspect, export and view them.",
        epilog="Run 'nlimb COMMAND --help' for a command's options. Bad input exits with status 2.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def command(name, help, description, examples, run):
        # The raw formatter keeps the examples one per line; so wrap the description here.
        sub = commands.add_parser(
            name, help=help, description=textwrap.fill(description, 80),
            epilog="examples:\n" + "\n".join(f"  {e}" for e in examples),
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        sub.set_defaults(run=run)
        return sub

    count = command(
        "count", "count a grammar's designs and give its size bounds",
        "Print the exact number of complete designs a grammar derives, and the largest and smallest "
        "design sizes (bodies, joints, hinge dofs, capsules); the engine pads batches to the largest.",
        ["nlimb count", "nlimb count --grammar my_grammar.toml"], cmd_count,
    )
    count.add_argument("--grammar", default="hexapod", metavar="NAME_OR_FILE", help=GRAMMAR_HELP)

    sample = command(
        "sample", "sample random designs",
        "Sample designs from a grammar and print one line per design: its canonical id and a "
        "description. The same seed always gives the same designs.",
        ["nlimb sample --n 5", "nlimb sample --n 100 --mode uniform --seed 3 --out designs/"], cmd_sample,
    )
    sample.add_argument("--grammar", default="hexapod", metavar="NAME_OR_FILE", help=GRAMMAR_HELP)
    sample.add_argument("--seed", type=seed_int, default=0, metavar="N", help="random seed, 0 or more (default: %(default)s)")
    sample.add_argument("--n", type=positive_int, default=1, metavar="K", help="how many designs (default: %(default)s)")
    sample.add_argument(
        "--mode", choices=("rules", "uniform"), default="rules",
        help="'rules': every nonterminal picks one of its rules uniformly (the initial design "
        "distribution of N-LIMB); 'uniform': every complete design is equally likely (default: %(default)s)",
    )
    sample.add_argument(
        "--out", type=Path, metavar="DIR",
        help="also write each design to DIR/<id>.json (created if needed; files are written atomically)",
    )

    def design_argument(sub):
        sub.add_argument("design", type=Path, metavar="DESIGN.json", help="a design file, e.g. from 'nlimb sample --out'")
        sub.add_argument(
            "--grammar", metavar="NAME_OR_FILE",
            help="also replay the file's derivation in this grammar and check it gives the same robot",
        )

    show = command(
        "show", "print a readable summary of a design",
        "Print a design's totals, one row per rigid body (parent, part, mass, joint, mount, dofs) "
        "and one row per hinge (body, axis, limits, gear).",
        ["nlimb show designs/0123456789abcdef.json"], cmd_show,
    )
    design_argument(show)

    export = command(
        "export", "write a design as USD, MJCF, URDF and/or a self-contained HTML viewer",
        "Write a design as a USD stage with UsdPhysics schemas (.usda text, .usd/.usdc binary), "
        "a MuJoCo model (.xml), a URDF (.urdf) and/or a single HTML file that shows it in a browser "
        "without a server.",
        ["nlimb export d.json --usd d.usda", "nlimb export d.json --html d.html --usd d.usdc",
         "nlimb export d.json --mjcf d.xml --urdf d.urdf"], cmd_export,
    )
    design_argument(export)
    export.add_argument("--usd", type=Path, metavar="OUT.usda", help="write a USD file (.usda, .usd or .usdc)")
    export.add_argument("--html", type=Path, metavar="OUT.html", help="write an HTML viewer")
    export.add_argument("--mjcf", type=Path, metavar="OUT.xml", help="write a MuJoCo model (MJCF) with the engine's contact parameters")
    export.add_argument("--urdf", type=Path, metavar="OUT.urdf", help="write a URDF (links, joints, limits, inertias, collision capsules)")

    view = command(
        "view", "show a design in a meshcat viewer",
        "Draw a design in meshcat. Without --zmq-url this starts a meshcat server, prints the page "
        "to open in a browser and serves it until Ctrl-C; with --zmq-url it draws into that "
        "running server and exits.",
        ["nlimb view d.json --open", "nlimb view d.json --zmq-url tcp://127.0.0.1:6000"], cmd_view,
    )
    design_argument(view)
    view.add_argument("--zmq-url", metavar="URL", help="a running meshcat server's ZMQ address")
    view.add_argument("--open", action="store_true", help="open the viewer page in a web browser")

    evaluate = command(
        "evaluate", "evaluate designs with a trained controller",
        "Load the controller of a run folder of nlimb-train from its last checkpoint (for a baseline run, "
        "the best candidate's) and run deterministic episodes of a design file, or of designs sampled from "
        "the run's grammar, on the run's terrain or another. Prints each design's return, mean ± standard "
        "deviation over the episodes, and with --html writes the gait of the best design.",
        ["nlimb evaluate runs/flat --design d.json", "nlimb evaluate runs/flat --sample 8 --seed 1 --episodes 2",
         "nlimb evaluate runs/flat --design d.json --terrain gaps --html gait.html"], cmd_evaluate,
    )
    evaluate.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="a run folder of nlimb-train")
    which = evaluate.add_mutually_exclusive_group(required=True)
    which.add_argument("--design", type=Path, metavar="FILE.json", help="a design file, e.g. from 'nlimb sample --out'")
    which.add_argument("--sample", type=positive_int, metavar="N",
                       help="N designs from the run grammar's initial distribution (every rule uniform)")
    evaluate.add_argument("--seed", type=seed_int, default=0, metavar="S", help="seed of --sample (default: %(default)s)")
    evaluate.add_argument("--episodes", type=positive_int, metavar="K",
                          help="episodes per design (default: the run's run.eval_episodes)")
    evaluate.add_argument("--terrain", metavar="KIND", help="flat, gaps, walls or a .npy/.png heightfield (default: the run's)")
    evaluate.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto",
                          help="auto: CUDA if present, else CPU (default: %(default)s)")
    evaluate.add_argument("--html", type=Path, metavar="OUT.html", help="write the best design's gait as an HTML viewer")
    return parser


def os_error_message(e: OSError) -> str:
    if e.filename is not None and e.strerror:
        return f"{e.filename}: {e.strerror}"
    return str(e)


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit status (the console script exits with it)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # --help, --version and usage errors: keep argparse's output and status
        return e.code if isinstance(e.code, int) else BAD_INPUT
    try:
        return args.run(args)
    except CommandError as e:
        return report(str(e), e.status)
    except GrammarError as e:
        return report(str(e), BAD_INPUT)
    except BrokenPipeError:
        # The reader went away (nlimb sample --n 1000 | head): stop quietly, and keep Python from
        # failing again while flushing stdout at exit.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    except OSError as e:
        return report(os_error_message(e), BAD_INPUT)


def report(message: str, status: int) -> int:
    print(f"nlimb: error: {message}", file=sys.stderr)
    return status


if __name__ == "__main__":
    sys.exit(main())
