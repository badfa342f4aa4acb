"""The GPU machine's scripts (tools/device/*.sh), checked here because a mistake found there
costs scarce device time: each parses as bash, names scripts that exist, and passes the
benchmark tools only arguments they accept."""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
import tarfile
from pathlib import Path

import pytest
from test_tools import load_tool

DEVICE = Path(__file__).resolve().parents[2] / "tools" / "device"
SCRIPTS = sorted(DEVICE.glob("*.sh"))
CHECKED_TOOLS = ("bench", "bench_learner", "bench_resample", "experiments")


def logical_lines(script: Path) -> list[str]:
    """The script's lines with backslash continuations joined and comments dropped."""
    text = re.sub(r"\\\n\s*", " ", script.read_text())
    return [line for line in text.splitlines() if line.strip() and not line.lstrip().startswith("#")]


def tool_calls(script: Path) -> list[tuple[str, list[str]]]:
    """(tool, argv) of every `python[3] tools/NAME.py ...` in ``script``, with the script's
    simple variables (name=..., name=(...), a for loop's first value) and ${N:-default}
    expanded, other expansions replaced by a placeholder (1 for a command's output), cut at the first redirection or pipe."""
    variables: dict[str, str] = {}

    def expand(text: str) -> str:
        text = text.replace('"$@"', "")  # the caller's own extra arguments
        text = re.sub(r'"?\$\{(\w+)\[@\]\}"?', lambda v: variables.get(v.group(1), ""), text)
        text = re.sub(r"\$\{\w+:-([^}]*)\}", r"\1", text)
        text = re.sub(r"\$\{?(\w+)\}?", lambda v: variables.get(v.group(1), "X"), text)
        return re.sub(r"\$\([^)]*\)", "1", text)  # a command's output: a number where the scripts use one

    calls = []
    for line in logical_lines(script):
        m = re.fullmatch(r'\s*(\w+)=(\(.*\)|".*"|\S*)\s*', line)
        if m:
            variables[m.group(1)] = expand(m.group(2).strip('()"'))
        m = re.fullmatch(r"\s*(\w+)=\$\(.*", line)  # name=$(command or arithmetic): a number
        if m:
            variables[m.group(1)] = "1"
        m = re.match(r'\s*for (\w+) in ("[^"]*"|\S+)', line)  # a loop's variable: its first value
        if m:
            variables[m.group(1)] = m.group(2).strip('"')
        m = re.search(r"(?<![./\w])python3? tools/(\w+)\.py(.*)", line)
        if not m or m.group(1) not in CHECKED_TOOLS:
            continue  # (.base/tools/: the older tree's own tool, with that commit's arguments)
        argv = []
        for token in shlex.split(expand(m.group(2))):
            if token.startswith(("2>", ">", "|")):
                break
            argv.append(token)
        calls.append((m.group(1), argv))
    return calls


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.name)
def test_device_script_parses_and_names_existing_scripts(script):
    bash = shutil.which("bash")
    assert bash, "bash is needed"
    subprocess.run([bash, "-n", str(script)], check=True)
    root = DEVICE.parents[1]
    for named in re.findall(r"\btools/device/[\w.]+\.sh", script.read_text()):
        assert (root / named).is_file(), f"{script.name} runs {named}, which does not exist"


def test_device_scripts_pass_the_tools_only_arguments_they_accept():
    calls = [(script.name, tool, argv) for script in SCRIPTS for tool, argv in tool_calls(script)]
    # The scripts do call the tools: a parser that finds nothing would pass anything.
    assert {"bench", "bench_learner", "experiments"} <= {tool for _, tool, _ in calls}
    assert any("--pack-attention" in argv for _, _, argv in calls)
    for name, tool, argv in calls:
        try:
            load_tool(tool).parse_args(argv)
        except SystemExit as exc:
            pytest.fail(f"{name}: tools/{tool}.py rejects {' '.join(argv)} (exit {exc.code})")


def test_compile_caches_are_returned_once_and_restored_on_the_next_machine(tmp_path):
    """kernel_cache.sh: a machine that compiled Warp kernels and torch graphs returns both caches
    once; the next machine restores them and returns only a cache it added to."""
    bash = shutil.which("bash")
    script = str(DEVICE / "kernel_cache.sh")

    def on(machine: str, *args: str, env: dict | None = None) -> str:
        home = tmp_path / machine
        home.mkdir(exist_ok=True)
        done = subprocess.run([bash, script, *args], env={"HOME": str(home), "PATH": "/usr/bin:/bin", **(env or {})},
                              capture_output=True, text=True, check=True)
        return done.stdout

    def caches(machine: str) -> tuple[Path, Path]:
        home = tmp_path / machine / ".cache"
        return home / "warp", home / "torchinductor"

    def touch_later(path: Path, than: Path) -> None:
        later = than.stat().st_mtime + 5  # whatever the file system's resolution
        os.utime(path, (later, later))

    warp, torch_cache = caches("first")
    (warp / "1.19.0" / "dynamics_abc").mkdir(parents=True)
    (warp / "1.19.0" / "dynamics_abc" / "dynamics_abc.cubin").write_bytes(b"compiled")
    (torch_cache / "fxgraph").mkdir(parents=True)
    (torch_cache / "fxgraph" / "graph").write_bytes(b"traced")
    out = tmp_path / "out"
    out.mkdir()
    said = on("first", "save", str(out))
    assert "warp kernel cache returned" in said and "torch compile cache returned" in said
    assert on("first", "save", str(out)) == ""  # once per machine
    carried = tmp_path / "carried"
    carried.mkdir()
    for name in ("warp-cache.tgz", "torch-cache.tgz"):
        (out / name).rename(carried / name)
    # The next machine: a folder without the archives is passed over, the first that holds them restored.
    said = on("second", "restore", str(tmp_path / "stash"), str(carried))
    assert said.count("restored") == 2
    warp, torch_cache = caches("second")
    assert (warp / "1.19.0" / "dynamics_abc" / "dynamics_abc.cubin").read_bytes() == b"compiled"
    assert (torch_cache / "fxgraph" / "graph").read_bytes() == b"traced"
    assert not (warp / ".returned").exists() and not (torch_cache / ".returned").exists()
    assert on("second", "restore", str(carried)) == ""  # once per machine
    assert on("second", "save", str(out)) == "" and not list(out.iterdir())  # nothing new compiled there
    compiled = torch_cache / "fxgraph" / "new_shape"
    compiled.write_bytes(b"compiled there")
    touch_later(compiled, torch_cache / ".restored")
    said = on("second", "save", str(out))
    assert "torch compile cache returned" in said and "warp" not in said
    assert [p.name for p in out.iterdir()] == ["torch-cache.tgz"]
    # A later run on the same machine that compiles more returns the cache again, with it.
    (out / "torch-cache.tgz").unlink()
    touch_later(torch_cache / ".returned", compiled)  # that file's time was moved ahead
    assert on("second", "save", str(out)) == ""
    again = torch_cache / "fxgraph" / "another_shape"
    again.write_bytes(b"compiled later")
    touch_later(again, torch_cache / ".returned")
    assert "torch compile cache returned" in on("second", "save", str(out))
    with tarfile.open(out / "torch-cache.tgz") as tar:
        assert {"./fxgraph/new_shape", "./fxgraph/another_shape"} <= set(tar.getnames())
    # Where setup.sh points torch (TORCHINDUCTOR_CACHE_DIR), that folder is the one carried.
    elsewhere = tmp_path / "fifth" / "inductor"
    elsewhere.mkdir(parents=True)
    (elsewhere / "graph").write_bytes(b"traced")
    moved = tmp_path / "moved"
    moved.mkdir()
    assert "torch compile cache returned" in on("fifth", "save", str(moved), env={"TORCHINDUCTOR_CACHE_DIR": str(elsewhere)})
    assert "torch compile cache restored" in on("sixth", "restore", str(moved), env={"TORCHINDUCTOR_CACHE_DIR": str(tmp_path / "t6")})
    assert (tmp_path / "t6" / "graph").read_bytes() == b"traced"
    # A cache over the 16 MiB a returned file may have goes in 15-MiB parts that name their count;
    # restore joins a whole set, and warns of a set short of a part; one over the cap that leaves
    # room to carry it back is not returned, in one line.
    big = tmp_path / "seventh" / "inductor"
    (big / "triton").mkdir(parents=True)
    (big / "triton" / "kernels.cubin").write_bytes(os.urandom(17 * 2**20))  # gzip cannot shrink it
    parted = tmp_path / "parted"
    parted.mkdir()
    (parted / "experiments.tgz.part00").write_bytes(b"the call's own")
    said = on("seventh", "save", str(parted), env={"TORCHINDUCTOR_CACHE_DIR": str(big)})
    assert "torch compile cache returned as torch-cache.tgz in 2 parts" in said, said
    parts = ["torch-cache.tgz.part00of02", "torch-cache.tgz.part01of02"]
    assert sorted(p.name for p in parted.iterdir() if "torch" in p.name) == parts
    assert (parted / parts[0]).stat().st_size == 15 * 2**20
    assert not list(tmp_path.glob("parted.cache.*"))  # the staging folder is gone
    said = on("eighth", "restore", str(parted), env={"TORCHINDUCTOR_CACHE_DIR": str(tmp_path / "t8")})
    assert "torch compile cache restored from" in said and "(2 parts)" in said, said
    assert (tmp_path / "t8" / "triton" / "kernels.cubin").read_bytes() == (big / "triton" / "kernels.cubin").read_bytes()
    short = tmp_path / "short"
    short.mkdir()
    shutil.copy(parted / parts[0], short / parts[0])
    said = on("tenth", "restore", str(short), env={"TORCHINDUCTOR_CACHE_DIR": str(tmp_path / "t10")})
    assert "warning: could not restore the torch compile cache" in said and "part01of02 is missing" in said, said
    assert not (tmp_path / "t10" / ".restored").exists()
    capped = tmp_path / "capped"
    capped.mkdir()
    (big / ".returned").unlink()  # as on a machine that had not returned it yet
    said = on("ninth", "save", str(capped), env={"TORCHINDUCTOR_CACHE_DIR": str(big), "NLIMB_CACHE_CAP_MIB": "16"})
    assert "torch compile cache not returned" in said and "over the 16 MiB cap" in said, said
    assert not list(capped.iterdir()) and not (big / ".returned").exists()
    # No room among the files a call returns: nothing is added.
    warp, _ = caches("third")
    warp.mkdir(parents=True)
    (warp / "m.cubin").write_bytes(b"x")
    full = tmp_path / "full"
    full.mkdir()
    for i in range(8):
        (full / f"part{i}").write_bytes(b"")
    assert "8 files are taken" in on("third", "save", str(full)) and not (full / "warp-cache.tgz").exists()
    # A corrupt archive warns and does not stop setup; the other cache is still restored.
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "warp-cache.tgz").write_bytes(b"not gzip")
    (carried / "torch-cache.tgz").rename(bad / "torch-cache.tgz")
    said = on("fourth", "restore", str(bad))
    assert "warning: could not restore the warp kernel cache" in said and "torch compile cache restored" in said
    # No folder named: one line, exit 2, nothing written.
    for verb in ("save", "restore"):
        done = subprocess.run([bash, script, verb], env={"HOME": str(tmp_path / "seventh"), "PATH": "/usr/bin:/bin"},
                              capture_output=True, text=True)
        assert done.returncode == 2 and done.stderr.count("\n") == 1 and "name the folder" in done.stderr


def test_kept_caches_replace_the_last_whole_and_never_take_a_short_set(tmp_path):
    """kernel_cache.sh keep (here, after a call): a returned cache replaces the one kept for the
    next machine, whole or as parts, beside the folder's other files; a set short of a part is
    refused in one line and the last whole one stays."""
    root, call = tmp_path / "repo", tmp_path / "call"
    (root / ".devpayload" / "caches").mkdir(parents=True)
    (root / ".devpayload" / "torch-cache").mkdir()
    (root / ".devpayload" / "caches" / "other.txt").write_bytes(b"stays")
    (root / ".devpayload" / "torch-cache" / "torch-cache.tgz").write_bytes(b"old whole")
    call.mkdir()

    def keep() -> str:
        return subprocess.run([shutil.which("bash"), str(DEVICE / "kernel_cache.sh"), "keep", str(call)], cwd=root,
                              env={"HOME": str(tmp_path), "PATH": "/usr/bin:/bin"}, capture_output=True, text=True,
                              check=True).stdout

    (call / "warp-cache.tgz").write_bytes(b"warp")
    (call / "torch-cache.tgz.part00of02").write_bytes(b"a")
    (call / "torch-cache.tgz.part01of02").write_bytes(b"b")
    said = keep()
    assert "warp kernel cache kept in .devpayload/caches/" in said and "torch compile cache kept" in said, said
    assert sorted(p.name for p in (root / ".devpayload" / "caches").iterdir()) == ["other.txt", "warp-cache.tgz"]
    torch_kept = root / ".devpayload" / "torch-cache"
    assert sorted(p.name for p in torch_kept.iterdir()) == ["torch-cache.tgz.part00of02", "torch-cache.tgz.part01of02"]
    (call / "torch-cache.tgz.part01of02").unlink()
    (call / "warp-cache.tgz").unlink()
    said = keep()
    assert said.count("\n") == 1 and "torch compile cache not kept" in said and "part01of02 is missing" in said, said
    assert (torch_kept / "torch-cache.tgz.part01of02").read_bytes() == b"b"
    assert not (torch_kept.parent / "torch-cache.new").exists()


def test_setup_points_torch_at_the_carried_cache_before_restoring_it():
    """setup.sh sets TORCHINDUCTOR_CACHE_DIR (which the runs it is sourced for inherit) before
    kernel_cache.sh restores into it; without it torch's caches would go to a folder nothing carries."""
    lines = logical_lines(DEVICE / "setup.sh")
    exported = next(i for i, line in enumerate(lines) if line.startswith("export TORCHINDUCTOR_CACHE_DIR="))
    restored = next(i for i, line in enumerate(lines) if "kernel_cache.sh restore" in line)
    assert exported < restored


def test_stash_copies_parts_flat_and_wheel_folders_whole(tmp_path):
    """stash.sh: a payload part's files go straight into the stash, where half b's install.sh
    joins them; a folder of wheels keeps its own name; a folder not carried is named, not fatal."""
    part, wheels, stash = tmp_path / "a2", tmp_path / "mc", tmp_path / "stash"
    part.mkdir()
    wheels.mkdir()
    (part / "warp-slim.part01").write_bytes(b"middle")
    (wheels / "meshcat-0.3.2-py3-none-any.whl").write_bytes(b"wheel")
    done = subprocess.run([shutil.which("bash"), str(DEVICE / "stash.sh"), str(part), str(wheels), str(tmp_path / "absent")],
                          env={"NLIMB_STASH": str(stash), "PATH": "/usr/bin:/bin"}, capture_output=True, text=True, check=True)
    assert (stash / "warp-slim.part01").read_bytes() == b"middle"
    assert (stash / "mc" / "meshcat-0.3.2-py3-none-any.whl").read_bytes() == b"wheel"
    assert "absent was not carried; skipped" in done.stdout


def test_check_carry_adds_the_travelling_tree_to_what_a_call_carries(tmp_path):
    def check(*dirs: str, cwd=DEVICE.parents[1]):
        return subprocess.run([shutil.which("bash"), str(DEVICE / "check_carry.sh"), *dirs], cwd=cwd,
                              env={"PYTHON": sys.executable, "PATH": os.environ["PATH"]}, capture_output=True, text=True)

    small = check()
    assert small.returncode == 0 and re.match(r"tree [\d.]+ MiB \+  = [\d.]+ MiB of 64", small.stdout), small.stderr
    big = tmp_path / "big"
    big.mkdir()
    with open(big / "blob", "wb") as f:
        f.truncate(65 * 2**20)  # sparse, but du -b counts its length
    over = check(str(big))
    assert over.returncode == 1 and "of 64" in over.stdout
    missing = check(str(tmp_path / "absent"))
    assert missing.returncode == 2 and "does not exist" in missing.stderr
    outside = tmp_path / "outside"
    outside.mkdir()
    elsewhere = check(cwd=outside)
    assert elsewhere.returncode == 2 and "not inside a git checkout" in elsewhere.stderr


def test_experiment_folder_lays_out_a_packed_export_once_and_refuses_two(tmp_path):
    """experiment_folder.sh, which experiments_chunk.sh runs first: a packed export is unpacked
    beside its parts once, a plain one is used as it is, and two exports carried together (or
    none, or a broken archive) give one line and exit 2."""
    bash = shutil.which("bash")
    tool = load_tool("experiments")
    exp, root = tmp_path / "exp", tmp_path / ".exp"
    assert tool.main(["plan", "--dir", str(exp), "--profile", "tiny", "--terrains", "flat"]) == 0

    def folder() -> subprocess.CompletedProcess:
        env = {**os.environ, "PYTHON": sys.executable}
        return subprocess.run([bash, str(DEVICE / "experiment_folder.sh"), str(root)], env=env,
                              capture_output=True, text=True)

    def refused(why: str) -> None:
        done = folder()
        assert done.returncode == 2 and done.stdout == "" and why in done.stderr.strip().splitlines()[-1]

    refused("no experiment in")
    assert tool.main(["export", "--dir", str(exp), "--to", str(root / "packed"), "--packed"]) == 0
    done = folder()
    assert done.returncode == 0 and done.stdout == f"{root}/packed/experiments\n" and "unpacked" in done.stderr
    assert (root / "packed" / "experiments" / "state.json").is_file()
    (root / "packed" / "experiments" / "marker").write_text("progress made here")
    done = folder()  # the next call on the same machine: laid out already, kept as it is
    assert done.returncode == 0 and "unpacked" not in done.stderr
    assert (root / "packed" / "experiments" / "marker").exists()
    assert tool.main(["export", "--dir", str(exp), "--to", str(root / "experiments")]) == 0
    refused("both")
    shutil.rmtree(root / "packed")
    done = folder()
    assert done.returncode == 0 and done.stdout == f"{root}/experiments\n"
    shutil.rmtree(root)
    (root / "packed").mkdir(parents=True)
    (root / "packed" / "experiments.tgz.part00").write_bytes(b"cut short")
    refused("could not lay out")
