"""Fuzzing the command lines with malformed inputs, from a seeded generator.

Grammars, part libraries, config files, ``--set`` values, heightfields (.npy, .png) and design
files are truncated, bit-flipped, given wrong types and out-of-range values. Every run, in
process through ``main(argv)``, must either accept the input (a mutation can leave it valid) or
refuse it with one line on stderr and a non-zero exit; never a traceback; and no input file
changes. (Checkpoints are fuzzed with the run loop's own tests.)
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
from grammar_files import LIBRARY, SMALL_GRAMMAR, recursive_grammar

from nlimb import cli
from nlimb.grammar import load_grammar
from nlimb.learn import train
from nlimb.learn.config import LIMITS

CASES = 40  # per kind of input
# Another seed explores other inputs: NLIMB_FUZZ_SEED=7 pytest tests/cli/test_fuzz.py
SEED = int(os.environ.get("NLIMB_FUZZ_SEED", "0"))
WEIRD_VALUES = ["-1", "0", "nan", "inf", "-inf", "1e400", "99999999999999999999", '"x"', '""', "[]", "{}", "true",
                "[1, \"a\"]", "-0.0", "1e-320", "{ a = 1 }", "[[1, 2], [3]]", '"\\u0000"']
JSON_VALUES = [None, True, -1, 0, 1e308, -1e308, 2**70, "x", "", [], {}, [[1, 2], [3]], {"a": 1}, [None], 0.5]


def mutate_text(rng: np.random.Generator, text: str) -> bytes:
    """One random corruption of a TOML or JSON text."""
    data = text.encode()
    kind = rng.integers(6)
    if kind == 0:  # truncated
        return data[: rng.integers(len(data))]
    if kind == 1:  # bits flipped
        out = bytearray(data)
        for _ in range(rng.integers(1, 9)):
            out[rng.integers(len(out))] ^= 1 << int(rng.integers(8))
        return bytes(out)
    if kind == 2:  # a line dropped or doubled
        lines = text.splitlines(keepends=True)
        i = int(rng.integers(len(lines)))
        lines[i:i + 1] = [] if rng.integers(2) else [lines[i], lines[i]]
        return "".join(lines).encode()
    if kind == 3:  # bytes that are not UTF-8
        i = int(rng.integers(len(data)))
        return data[:i] + bytes(rng.integers(128, 256, size=3).astype(np.uint8)) + data[i:]
    # a value replaced by one of the wrong type or range
    values = list(re.finditer(r"(?<=[=:] )[^,\n}\]]+", text))
    m = values[int(rng.integers(len(values)))]
    return (text[: m.start()] + WEIRD_VALUES[int(rng.integers(len(WEIRD_VALUES)))] + text[m.end():]).encode()


def mutate_json(rng: np.random.Generator, data) -> bytes:
    """A design file with one field deleted or replaced, or its text corrupted."""
    if rng.integers(3) == 0:
        return mutate_text(rng, json.dumps(data, indent=1))
    data = json.loads(json.dumps(data))
    node, key = data, None
    while True:  # walk down to a random leaf or container
        keys = list(node) if isinstance(node, dict) else list(range(len(node))) if isinstance(node, list) else []
        if not keys or (key is not None and rng.integers(3) == 0):
            break
        key = keys[int(rng.integers(len(keys)))]
        parent, node = node, node[key]
    if key is None:
        return b"[]"
    if isinstance(parent, dict) and rng.integers(4) == 0:
        del parent[key]
    else:
        parent[key] = JSON_VALUES[int(rng.integers(len(JSON_VALUES)))]
    return json.dumps(data).encode()


def snapshot(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.rglob("*"))
            if p.is_file()}


def check(capsys, main, argv, prefix, folder: Path) -> int:
    """Run one command; it must succeed or fail with one line. Returns its exit status."""
    before = snapshot(folder)
    status = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    assert "Traceback" not in err and "Traceback" not in out, (argv, err)
    if status != 0:
        lines = err.splitlines()
        assert len(lines) == 1 and lines[0].startswith(prefix), (argv, err)
    assert snapshot(folder) == before, argv  # inputs are never written
    return status


def run_nlimb(capsys, argv, folder):
    return check(capsys, cli.main, argv, "nlimb: error: ", folder)


def run_train(capsys, argv, folder):
    status = check(capsys, train.main, [*argv, "--dry-run", "--device", "cpu", "--out", folder / "run"],
                   "nlimb-train: error: ", folder)
    assert not (folder / "run").exists()  # a dry run writes nothing
    return status


def expect_mostly_refused(statuses):
    """The corruptions must be caught, not mostly harmless: at least half are refused."""
    assert sum(s != 0 for s in statuses) >= len(statuses) / 2, statuses


@pytest.fixture
def inputs(tmp_path):
    folder = tmp_path / "inputs"
    folder.mkdir()
    (folder / "parts.toml").write_text(LIBRARY)
    return folder


def test_fuzz_grammars(capsys, inputs):
    rng = np.random.default_rng([SEED, 1])
    statuses = []
    for k in range(CASES):
        base = SMALL_GRAMMAR if k % 2 else recursive_grammar(4)
        path = inputs / f"g{k}.toml"
        path.write_bytes(mutate_text(rng, base))
        command = ("count", "sample --n 3 --mode uniform", "sample --n 3")[k % 3].split()
        statuses.append(run_nlimb(capsys, [*command, "--grammar", path], inputs))
    expect_mostly_refused(statuses)


def test_fuzz_part_libraries(capsys, inputs):
    rng = np.random.default_rng([SEED, 2])
    grammar = inputs / "g.toml"
    grammar.write_text(SMALL_GRAMMAR)
    statuses = []
    for k in range(CASES):
        (inputs / "parts.toml").write_bytes(mutate_text(rng, LIBRARY))
        statuses.append(run_nlimb(capsys, ["count" if k % 2 else "sample", "--grammar", grammar], inputs))
    expect_mostly_refused(statuses)


CONFIG = """grammar = "hexapod"
[run]
steps = 4096
seed = 3
eval_episodes = 1
checkpoint_every = 2
[env]
terrain = "gaps"
num_envs = 4
terrain_count = 1
max_episode_steps = 100
[env.sim]
substeps = 4
gravity = [0.0, 0.0, -9.81]
[env.reward]
progress = 3.8
[ppo]
num_steps = 16
num_minibatches = 2
learning_rate = 3e-4
gamma = 0.99
[design]
max_grad_norm = 1.0
[coopt]
t0 = 1000
[model]
embed_dim = 8
num_heads = 2
[generalization]
milestones = [0.5, 1.0]
"""


def test_fuzz_config_files(capsys, inputs):
    rng = np.random.default_rng([SEED, 3])
    statuses = []
    for k in range(CASES):
        path = inputs / f"c{k}.toml"
        path.write_bytes(mutate_text(rng, CONFIG))
        statuses.append(run_train(capsys, ["--config", path], inputs))
    expect_mostly_refused(statuses)


def test_fuzz_set_overrides(capsys, inputs):
    rng = np.random.default_rng([SEED, 4])
    names = sorted(LIMITS) + ["run", "env.sim", "nope", "run.seed.x", "ppo.", ".", "env.terrain_params.depth",
                              "run.device", "run.compile", "grammar", "env.terrain"]
    values = [v.strip('"') for v in WEIRD_VALUES] + ["1,2", "a=b", "cuda:7", "hexapod", "/nonexistent.npy"]
    statuses = []
    for _ in range(CASES * 2):
        argv = []
        for _ in range(int(rng.integers(1, 4))):
            argv += ["--set", f"{names[int(rng.integers(len(names)))]}={values[int(rng.integers(len(values)))]}"]
        statuses.append(run_train(capsys, argv, inputs))
    expect_mostly_refused(statuses)


def png_bytes(width: int, height: int, pixels: bytes | None = None) -> bytes:
    """A greyscale 8-bit PNG, built by hand so that its header can claim any size."""
    def chunk(kind, body):
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    rows = pixels if pixels is not None else b"".join(b"\x00" + bytes(width) for _ in range(min(height, 64)))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(rows)) + chunk(b"IEND", b""))


def npy_bytes(array) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array, allow_pickle=True)
    return buffer.getvalue()


def heightfields(rng: np.random.Generator):
    """(suffix, bytes) of broken or unusable heightfields, and a few that are fine."""
    good_npy = npy_bytes(rng.normal(size=(20, 10)).astype(np.float32))
    good_png = png_bytes(10, 20)
    fixed = [
        (".npy", npy_bytes(np.full((20, 10), np.nan))), (".npy", npy_bytes(np.full((20, 10), np.inf))),
        (".npy", npy_bytes(np.full((20, 10), 1e39))),  # finite, but not in float32
        (".npy", npy_bytes(np.zeros((20, 10), complex))), (".npy", npy_bytes(np.array([["a"] * 10] * 20))),
        (".npy", npy_bytes(np.array([[object()]] * 4))), (".npy", npy_bytes(np.zeros((4, 4, 4)))),
        (".npy", npy_bytes(np.zeros((1, 1)))), (".npy", npy_bytes(np.zeros(7))), (".npy", npy_bytes(np.float64(3))),
        (".npy", npy_bytes(np.zeros((5000, 2), np.float32))),  # past the size limit
        (".npy", good_npy.replace(b"(20, 10)", b"(99999, 99999)")),  # a header that lies
        (".png", png_bytes(8000, 8000)), (".png", png_bytes(1, 1)), (".png", png_bytes(4097, 2)),
        (".npy", b""), (".png", b""), (".npy", good_npy), (".png", good_png),
    ]
    for suffix, data in fixed:
        yield suffix, data
    for _ in range(CASES):
        suffix, data = (".npy", good_npy) if rng.integers(2) else (".png", good_png)
        data = bytearray(data[: rng.integers(1, len(data))] if rng.integers(2) else data)
        for _ in range(rng.integers(0, 6)):
            data[rng.integers(len(data))] ^= 1 << int(rng.integers(8))
        yield suffix, bytes(data)


def test_fuzz_heightfields(capsys, inputs):
    rng = np.random.default_rng([SEED, 5])
    statuses = []
    for k, (suffix, data) in enumerate(heightfields(rng)):
        path = inputs / f"h{k}{suffix}"
        path.write_bytes(data)
        statuses.append(run_train(capsys, ["--terrain", path, "--envs", "4", "--steps", "1e4"], inputs))
    expect_mostly_refused(statuses)


def test_fuzz_design_files(capsys, inputs, tmp_path):
    out = tmp_path / "out"
    rng = np.random.default_rng([SEED, 6])
    design = json.loads(load_grammar("hexapod").sample(seed=2).to_json())
    statuses = []
    for k in range(CASES * 2):
        path = inputs / f"d{k}.json"
        path.write_bytes(mutate_json(rng, design))
        argv = [["show", path], ["show", path, "--grammar", "hexapod"], ["export", path, "--usd", out / f"d{k}.usda"],
                ["export", path, "--html", out / f"d{k}.html"]][k % 4]
        statuses.append(run_nlimb(capsys, argv, inputs))
    expect_mostly_refused(statuses)
