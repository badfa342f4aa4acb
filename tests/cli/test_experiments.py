"""tools/experiments.py: the whole protocol at a tiny budget on the CPU, in chunks that stop
with SIGTERM and resume, its state file, and the report it writes."""

from __future__ import annotations

import copy
import gzip
import json
import re
from pathlib import Path

import pytest
from test_tools import load_tool

tool = load_tool("experiments")

ITERATION = 4 * 8  # the tiny profile's env steps per PPO iteration


def read_json(path):
    return json.loads(path.read_text())


def iterations(run_dir):
    return [json.loads(line)["iteration"] for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


def one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("experiments: error: "), err
    return err[0]


def test_plan_fixes_the_protocol_and_refuses_bad_input(tmp_path, capsys):
    exp = tmp_path / "exp"
    assert tool.main(["status", "--dir", str(exp)]) == 2  # nothing planned there
    assert "no state file" in one_error_line(capsys)
    for argv in (["--budget", "0"], ["--budget", "1e3", "--generalization", "gaps", "--terrains", "flat"],
                 ["--seeds", "1", "1"], ["--methods", "ablation"], ["--chunk-minutes", "-1"],
                 ["--budget", "100"]):  # a budget the baselines' plans cannot split
        assert tool.main(["plan", "--dir", str(exp), "--profile", "tiny", *argv]) == 2, argv
        one_error_line(capsys)
    assert not exp.exists()  # bad input writes nothing

    exp = tmp_path / "planned"
    assert tool.main(["plan", "--dir", str(exp), "--profile", "tiny", "--terrains", "gaps", "walls", "--seeds", "3"]) == 0
    out = capsys.readouterr().out
    assert "T0 = 32" in out and "gaps/ablation/s3" in out and "walls/nlimb/s3" in out
    assert "gaps/generalization/s3" in out and "walls/generalization" not in out  # the first terrain's study
    # 320 steps in windows of 4 envs x 24 steps: resamples at 96, 192 and 288, all after T0 = 32.
    assert "3 resamples, about 3 design-distribution updates" in out
    state = read_json(exp / "state.json")
    assert state["protocol"]["budget"] == 320 and state["protocol"]["t0"] == 32
    assert list(state["runs"]) == ["gaps/nlimb/s3", "gaps/random-search/s3", "gaps/ablation/s3",
                                   "gaps/generalization/s3", "walls/nlimb/s3", "walls/random-search/s3",
                                   "walls/ablation/s3"]
    assert all(r["status"] == "pending" for r in state["runs"].values())
    # The protocol is the state file's now: a contradicting option is refused, a matching one is fine.
    assert tool.main(["run", "--dir", str(exp), "--seeds", "0", "1"]) == 2
    assert "--seeds" in one_error_line(capsys)
    assert tool.main(["status", "--dir", str(exp), "--seeds", "3", "--only", "walls/ablation"]) == 0
    assert "walls/ablation/s3" in capsys.readouterr().out
    assert tool.main(["run", "--dir", str(exp), "--only", "walls/nlimb/s0"]) == 2  # no seed 0 here
    assert "matches no run" in one_error_line(capsys)

    # What runs next: a partial run, then a study that can start (both weigh on every export until
    # they finish), then the plan's order, seed by seed.
    planned = tool.Experiment(exp, state["protocol"], copy.deepcopy(state))
    planned.state["runs"]["gaps/nlimb/s3"]["status"] = "done"
    milestones = exp / "gaps" / "nlimb-s3" / "checkpoints" / "milestones"
    milestones.mkdir(parents=True)
    (milestones / "ckpt_0000001.pt").write_bytes(b"milestone")  # what its study starts from
    planned.state["runs"]["walls/nlimb/s3"]["status"] = "partial"
    planned.state["runs"]["walls/ablation/s3"].update(status="failed", env_steps=64)  # it has a checkpoint
    planned.state["runs"]["gaps/ablation/s3"]["status"] = "failed"  # failed at once: nothing to carry
    todo = [r["key"] for r in sorted(planned.runs, key=planned.urgency)
            if planned.record(r)["status"] != "done" and not planned.blocked(r)]
    assert todo == ["walls/nlimb/s3", "walls/ablation/s3", "gaps/generalization/s3", "gaps/random-search/s3",
                    "gaps/ablation/s3", "walls/random-search/s3"]

    # Pending runs go seed by seed: every terrain and method gets seed 0 before any gets seed 1.
    two = tmp_path / "two-seeds"
    assert tool.main(["plan", "--dir", str(two), "--profile", "tiny", "--terrains", "flat", "gaps",
                      "--seeds", "0", "1", "--generalization", "none"]) == 0
    fresh = tool.Experiment(two, read_json(two / "state.json")["protocol"], read_json(two / "state.json"))
    assert [r["key"] for r in sorted(fresh.runs, key=fresh.urgency)] == [
        f"{t}/{m}/s{seed}" for seed in (0, 1) for t in ("flat", "gaps") for m in ("nlimb", "random-search", "ablation")]

    # A chunk its driver never closed (the driver was killed) is recorded as lost, and the run resumes.
    state["runs"]["gaps/nlimb/s3"]["active"] = {"index": 1, "env_steps_before": 0, "commit": "c", "card": "CPU"}
    (exp / "state.json").write_text(json.dumps(state))
    assert tool.main(["run", "--dir", str(exp), "--max-minutes", "0.01"]) == 0  # too little time for a chunk
    record = read_json(exp / "state.json")["runs"]["gaps/nlimb/s3"]
    assert "active" not in record and record["chunks"][0]["ended"] == "driver-killed" and record["status"] == "partial"


@pytest.mark.slow
def test_tiny_protocol_in_chunks_resumes_and_reports(tmp_path, small_grammar, capsys):
    exp, docs = tmp_path / "exp", tmp_path / "docs"
    base = ["--dir", str(exp)]
    first_chunk = ["--chunk-iterations", "3", "--max-chunks", "1"]
    # N-LIMB seed 0 and the ablation seed 0 each get a first chunk that ends after 3 iterations.
    assert tool.main(["run", *base, "--profile", "tiny", "--terrains", "flat", "--grammar", str(small_grammar),
                      "--only", "flat/nlimb/0", *first_chunk]) == 0
    assert tool.main(["run", *base, "--only", "flat/ablation/s0", *first_chunk]) == 0
    state = read_json(exp / "state.json")
    for key in ("flat/nlimb/s0", "flat/ablation/s0"):
        record = state["runs"][key]
        [chunk] = record["chunks"]
        assert record["status"] == "partial" and chunk["start"] == "fresh" and chunk["card"] == "CPU" and chunk["commit"]
        assert chunk["code"] == tool.code_digest()
        # SIGTERM follows the 3rd iteration's log line within the driver's 0.1 s poll, about one
        # tiny iteration: the run stops at the end of the 3rd or a later one, well short of its 10.
        after = chunk["env_steps_after"]
        assert after % ITERATION == 0 and 3 * ITERATION <= after <= 6 * ITERATION and chunk["wall_s"] > 0
    # N-LIMB stops at an iteration's end with a checkpoint; a process without a SIGTERM handler
    # dies, and resumes from its last checkpoint.
    assert state["runs"]["flat/nlimb/s0"]["chunks"][0]["exit"] == 143
    assert state["runs"]["flat/ablation/s0"]["chunks"][0]["ended"] in ("stopped", "terminated")
    assert state["runs"]["flat/random-search/s0"]["status"] == "pending"

    # N-LIMB seed 0 to its end, then the first chunk of its generalisation study, stopped inside
    # the first separately trained design (2 iterations each): its checkpoint is kept.
    assert tool.main(["run", *base, "--only", "flat/nlimb/s0"]) == 0
    assert tool.main(["run", *base, "--only", "flat/generalization", "--chunk-iterations", "2", "--max-chunks", "1"]) == 0
    study = read_json(exp / "state.json")["runs"]["flat/generalization/s0"]
    assert study["status"] == "partial" and list((exp / "flat" / "nlimb-s0" / "generalization" / "checkpoints").glob("ckpt_*"))

    # The rest on another machine, as a GPU slot runs it: an exported copy (what later chunks
    # read: the study's checkpoints and its run's milestones, no finished run's checkpoints, no
    # pictures), packed as the device scripts carry it and laid out there, the partial runs
    # resume there and the others run whole, and what changed comes back in parts.
    slot, archive = tmp_path / "slot" / "experiments", tmp_path / "out" / "experiments.tgz"
    assert tool.main(["export", *base, "--to", str(tmp_path / "packed"), "--packed"]) == 0
    assert tool.main(["unpack", "--dir", str(slot), "--archive", str(tmp_path / "packed" / "experiments.tgz")]) == 0
    carried = {p.relative_to(slot) for p in slot.rglob("*") if p.is_file()}
    in_checkpoints = [p for p in carried if "checkpoints" in p.parts]
    assert {p.parts[:3] for p in in_checkpoints} == {("flat", "nlimb-s0", "checkpoints"),
                                                      ("flat", "nlimb-s0", "generalization"),
                                                      ("flat", "ablation-s0", "checkpoints")}
    assert all("milestones" in p.parts for p in in_checkpoints if p.parts[2] == "checkpoints" and p.parts[1] == "nlimb-s0")
    assert not any(p.suffix in (".gif", ".png", ".html", ".usda") or "tb" in p.parts for p in carried)
    # Metrics go with their unfinished runs only (the study's, inside nlimb-s0/generalization/).
    assert Path("flat/nlimb-s0/metrics.jsonl") not in carried and Path("flat/ablation-s0/metrics.jsonl") in carried
    # The slot's chunks record the commit the copy was exported at, not the slot's own .git.
    manifest = read_json(slot / ".carried.json")
    assert manifest["commit"] == tool.git_commit()
    (slot / ".carried.json").write_text(json.dumps({**manifest, "commit": "feedface"}))
    chunks_here = {k: len(r["chunks"]) for k, r in read_json(exp / "state.json")["runs"].items()}
    # Two chunks at once, each signalled after its 2nd iteration (as at a call's end; the study
    # may finish first), then the rest, where a stopped run resumes.
    def chunks_since(counts):
        return [c for k, r in read_json(slot / "state.json")["runs"].items() for c in r["chunks"][counts[k]:]]

    assert tool.main(["run", "--dir", str(slot), "--parallel", "2", "--chunk-iterations", "2", "--max-chunks", "2"]) == 0
    stopped = chunks_since(chunks_here)
    assert len(stopped) == 2 and all(c["shared_s"] > 0 for c in stopped)
    assert {c["ended"] for c in stopped} <= {"stopped", "terminated", "finished"} and "stopped" in {c["ended"] for c in stopped}
    after_stop = {k: len(r["chunks"]) for k, r in read_json(slot / "state.json")["runs"].items()}
    capsys.readouterr()
    assert tool.main(["run", "--dir", str(slot), "--parallel", "2"]) == 0
    in_slot, rest = chunks_since(chunks_here), chunks_since(after_stop)
    assert {c["commit"] for c in in_slot} == {"feedface"}
    # Never two runs of one terrain and seed at once (they write into one N-LIMB folder), and two
    # at once where they may: the driver's start and end lines, in order.
    running, most, out = set(), 0, capsys.readouterr().out
    for line in out.splitlines():
        if m := re.match(r"experiments: (\S+) chunk \d+ (\(|\w+ after)", line):
            key = m.group(1)
            if m.group(2) == "(":
                group = (key.split("/")[0], key.split("/")[2])
                assert all((k.split("/")[0], k.split("/")[2]) != group for k in running), (key, running)
                running.add(key)
                most = max(most, len(running))
            else:
                running.discard(key)
    assert most == 2 and not running
    assert all(0 <= c.get("shared_s", 0) <= c["wall_s"] for c in in_slot)
    # The call's rate: steps over the span of its chunks, not over the sum of their wall times.
    added = sum(c["env_steps_after"] - c["env_steps_before"] for c in rest)
    assert re.search(rf"experiments: {len(rest)} chunk\(s\) added {added:,} env steps in \d+ s from the first", out)
    assert tool.main(["pack", "--dir", str(slot), "--archive", str(archive)]) == 0
    assert tool.main(["unpack", *base, "--archive", str(archive) + ".part00"]) == 0
    assert read_json(exp / "state.json") == read_json(slot / "state.json")
    assert tool.main(["unpack", *base, "--archive", str(tmp_path / "out" / "nothing")]) == 2
    assert "no parts" in one_error_line(capsys)
    state = read_json(exp / "state.json")
    # The ablation finished in the slot: its checkpoints did not come back, and the one it
    # resumed from, deleted there, is deleted here.
    assert list((slot / "flat" / "ablation-s0" / "checkpoints").glob("ckpt_*"))
    assert not list((exp / "flat" / "ablation-s0" / "checkpoints").glob("ckpt_*"))
    assert {k: r["status"] for k, r in state["runs"].items()} == dict.fromkeys(
        [f"flat/{m}/s{s}" for s in (0, 1) for m in ("nlimb", "random-search", "ablation")] + ["flat/generalization/s0"],
        "done")
    for key in ("flat/nlimb/s0", "flat/ablation/s0"):
        chunks = state["runs"][key]["chunks"]
        assert [c["start"] for c in chunks] == ["fresh", "resume"] and chunks[1]["ended"] == "finished"
    study_ends = [c["ended"] for c in state["runs"]["flat/generalization/s0"]["chunks"]][1:]
    assert study_ends[-1] == "finished" and set(study_ends[:-1]) <= {"stopped", "terminated"}  # the slot's stop
    run = exp / "flat"
    # Nothing lost or logged twice: N-LIMB's 320 steps are 10 iterations, the ablation's and the
    # study's iterations follow on from their checkpoints.
    assert iterations(run / "nlimb-s0") == list(range(1, 11)) and state["runs"]["flat/nlimb/s0"]["env_steps"] == 320
    for folder in (run / "ablation-s0", run / "nlimb-s0" / "generalization"):
        logged = iterations(folder)
        assert logged == list(range(1, len(logged) + 1))
    assert iterations(run / "nlimb-s0" / "generalization") == [1, 2, 3, 4]  # 2 designs x 2 iterations
    ablation = read_json(run / "ablation-s0" / "baseline.json")
    assert ablation["budget"]["spent"] == state["runs"]["flat/ablation/s0"]["env_steps"] <= 320
    # Equal budgets, and the baselines' results joined their N-LIMB run (--compare-with).
    for seed in (0, 1):
        assert set(read_json(run / f"nlimb-s{seed}" / "baselines.json")) == {"random-search", "ablation"}
        assert {read_json(run / f"{m}-s{seed}" / "baseline.json")["budget"]["run_steps"]
                for m in ("random-search", "ablation")} == {320}
    assert (run / "nlimb-s0" / "generalization.json").exists()

    capsys.readouterr()
    assert tool.main(["status", *base]) == 0
    assert "runs: 7 done" in capsys.readouterr().out
    left_over = docs / "results" / "flat" / "nlimb-s0" / "gait_of_an_earlier_winner.html"
    left_over.parent.mkdir(parents=True, exist_ok=True)
    left_over.write_text("an earlier report's")
    assert tool.main(["report", *base, "--docs", str(docs)]) == 0
    assert not left_over.exists()  # the run no longer has it
    # Every run's console log is kept, gzipped, as the driver wrote it.
    logs = sorted((exp / "logs").glob("*.log"))
    assert logs and all(gzip.decompress((docs / "results" / "logs" / f"{log.name}.gz").read_bytes()) == log.read_bytes()
                        for log in logs)
    text = (docs / "RESULTS.md").read_text()
    assert "## Flat" in text and "170.1" in text and "card CPU" in text and "design-distribution updates" in text
    for method in ("nlimb", "random-search", "ablation"):
        assert f"| {method} | 2/2 | " in text
    # The slot's chunks shared the card (--parallel 2), and the wall times say how much.
    assert re.search(r"min \(\d+% of it beside another run's chunk\) \|", text)
    assert "### Generalisation (flat/generalization/s0)" in text and "## The paper's claims, checked" in text
    for figure in ("returns_flat.png", "entropy_flat.png"):
        assert (docs / "results" / "figures" / figure).stat().st_size > 1000 and figure in text
    study = read_json(docs / "results" / "flat" / "nlimb-s0" / "generalization.json")
    if any(p["fraction"] is not None for p in study["checkpoints"]):
        assert "generalization_flat.png" in text and (docs / "results" / "figures" / "generalization_flat.png").exists()
    assert read_json(docs / "results" / "state.json") == state
    assert not list((docs / "results").rglob("*.pt"))  # the study is done: no milestones kept
    kept = docs / "results" / "flat" / "ablation-s1" / "metrics.jsonl.gz"
    assert gzip.decompress(kept.read_bytes()) == (run / "ablation-s1" / "metrics.jsonl").read_bytes()
    assert not (kept.parent / "metrics.jsonl").exists()
    assert sum(1 for _ in (docs / "results").rglob("gait.html")) == 1  # the terrain's best pair only
    # Every finished run's best design with its gait episode's travel (distance, speed, time).
    best_rows = [line for line in text.splitlines() if line.startswith("| flat/") and "` |" in line]
    assert len(best_rows) == 6 and all(re.search(r"\| -?\d+\.\d m at -?\d+\.\d\d m/s in \d+\.\d s", r) for r in best_rows)
    # ... its body plan, a still picture and a USD file (the report writes the USD where the run
    # could not), both linked.
    assert all("torso of" in r and "best_design.png" in r and "best_design.usda" in r for r in best_rows)
    for folder in (f"{m}-s{seed}" for m in ("nlimb", "random-search", "ablation") for seed in (0, 1)):
        assert (docs / "results" / "flat" / folder / "best_design.png").stat().st_size > 1000
        assert "PhysicsRigidBodyAPI" in (docs / "results" / "flat" / folder / "best_design.usda").read_text()
    # The five claims, each with a verdict per terrain or run; the study's says whether it rose and fell.
    for claim in range(1, 6):
        assert re.search(rf"^{claim}\. ", text, re.M)
    assert re.search(r"- flat/generalization/s0: (too few milestones|[\d.]+ -> [\d.]+ while fixed)", text)
    assert re.search(r"- flat: sampled designs' mean -?[\d.]+ ± [\d.]+ at the last update \(2 seeds\)", text)
    assert "- flat/nlimb/s1: entropy " in text and "No account yet" in text
    # A hand-written account goes in as written, and survives the next report.
    (docs / "results" / "discussion.md").write_text("Walks on Flat; nothing on Gaps yet.")
    assert tool.main(["report", *base, "--docs", str(docs)]) == 0
    assert "Walks on Flat; nothing on Gaps yet." in (docs / "RESULTS.md").read_text()
    # A run folder that holds the report's own picture (as after a restore) shows it once.
    (run / "nlimb-s0" / "best_design.png").write_bytes((docs / "results" / "flat" / "nlimb-s0" / "best_design.png").read_bytes())
    assert tool.main(["report", *base, "--docs", str(docs)]) == 0
    row = next(line for line in (docs / "RESULTS.md").read_text().splitlines() if line.startswith("| flat/nlimb/s0 | `"))
    assert row.count("best_design.png") == 1


def test_export_pack_unpack_move_only_what_changed_and_refuse_what_would_lose_work(tmp_path, capsys):
    exp, slot, archive = tmp_path / "exp", tmp_path / "slot", tmp_path / "out" / "exp.tgz"
    assert tool.main(["plan", "--dir", str(exp), "--profile", "tiny", "--terrains", "flat"]) == 0
    run = exp / "flat" / "nlimb-s0"
    (run / "checkpoints" / "milestones").mkdir(parents=True)
    (run / "checkpoints" / "ckpt_0000002.pt").write_bytes(b"rolling")
    (run / "checkpoints" / "milestones" / "ckpt_0000001.pt").write_bytes(b"milestone")
    (run / "metrics.jsonl").write_text('{"iteration": 1}\n')
    (run / "gait.gif").write_bytes(b"GIF")
    assert tool.main(["export", "--dir", str(exp), "--to", str(slot), "--max-mib", "1e-6"]) == 2
    assert "over --max-mib (0.0 MiB)" in one_error_line(capsys) and not slot.exists()
    assert tool.main(["export", "--dir", str(exp), "--to", str(exp / "copy")]) == 2
    assert "inside the experiment folder" in one_error_line(capsys)
    assert tool.main(["export", "--dir", str(exp), "--to", str(slot)]) == 0
    assert sorted(str(p.relative_to(slot)) for p in slot.rglob("*") if p.is_file()) == [
        ".carried.json", "flat/nlimb-s0/checkpoints/ckpt_0000002.pt",
        "flat/nlimb-s0/checkpoints/milestones/ckpt_0000001.pt", "flat/nlimb-s0/metrics.jsonl", "state.json"]

    # In the slot: a new checkpoint replaces the old, the metrics grow, a picture is drawn.
    (slot / "flat" / "nlimb-s0" / "checkpoints" / "ckpt_0000002.pt").unlink()
    (slot / "flat" / "nlimb-s0" / "checkpoints" / "ckpt_0000003.pt").write_bytes(b"rolling 3")
    (slot / "flat" / "nlimb-s0" / "metrics.jsonl").write_text('{"iteration": 1}\n{"iteration": 2}\n')
    (slot / "flat" / "nlimb-s0" / "designs.png").write_bytes(b"PNG")
    state = read_json(slot / "state.json")
    state["updated"] = "9999-01-01T00:00:00Z"
    (slot / "state.json").write_text(json.dumps(state))
    capsys.readouterr()
    assert tool.main(["pack", "--dir", str(slot), "--archive", str(archive)]) == 0
    assert "packed 4 changed files (1 deleted) in 1 part(s)" in capsys.readouterr().out

    # A part cut short, and an archive of another experiment, are refused; nothing here changes.
    whole = (tmp_path / "out" / "exp.tgz.part00").read_bytes()
    (tmp_path / "out" / "exp.tgz.part00").write_bytes(whole[:len(whole) // 2])
    assert tool.main(["unpack", "--dir", str(exp), "--archive", str(archive)]) == 2
    assert "not a whole archive" in one_error_line(capsys)
    (tmp_path / "out" / "exp.tgz.part00").write_bytes(whole)
    other = tmp_path / "other"
    assert tool.main(["plan", "--dir", str(other), "--profile", "tiny", "--terrains", "gaps"]) == 0
    state_other = read_json(other / "state.json")
    state_other["created"] = "2000-01-01T00:00:00Z"
    (other / "state.json").write_text(json.dumps(state_other))
    assert tool.main(["unpack", "--dir", str(other), "--archive", str(archive)]) == 2
    assert "another experiment" in one_error_line(capsys)
    assert (run / "checkpoints" / "ckpt_0000002.pt").exists()

    assert tool.main(["unpack", "--dir", str(exp), "--archive", str(archive)]) == 0
    assert read_json(exp / "state.json")["updated"] == "9999-01-01T00:00:00Z"
    assert sorted(p.name for p in (run / "checkpoints").glob("ckpt_*")) == ["ckpt_0000003.pt"]
    assert (run / "metrics.jsonl").read_text().count("iteration") == 2
    assert (run / "designs.png").read_bytes() == b"PNG" and (run / "gait.gif").read_bytes() == b"GIF"
    # The same archive again is fine (same state); an older one than the state here is refused.
    assert tool.main(["unpack", "--dir", str(exp), "--archive", str(archive)]) == 0
    state["updated"] = "9999-12-31T00:00:00Z"
    (exp / "state.json").write_text(json.dumps(state))
    assert tool.main(["unpack", "--dir", str(exp), "--archive", str(archive)]) == 2
    assert "would lose progress" in one_error_line(capsys)


def test_a_packed_export_unpacks_there_into_the_same_copy(tmp_path, capsys):
    """`export --packed` carries the copy as one compressed archive; `unpack` lays it out on the
    slot as the folder export would have, its manifest included, so `pack` there returns only
    what changed."""
    exp, packed, slot, folder = tmp_path / "exp", tmp_path / "packed", tmp_path / "slot", tmp_path / "folder"
    assert tool.main(["plan", "--dir", str(exp), "--profile", "tiny", "--terrains", "flat"]) == 0
    run = exp / "flat" / "nlimb-s0"
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "ckpt_0000002.pt").write_bytes(bytes(200_000))  # padding compresses
    (run / "metrics.jsonl").write_text('{"iteration": 1}\n')
    assert tool.main(["export", "--dir", str(exp), "--to", str(packed), "--packed", "--max-mib", "0.1"]) == 0
    assert [p.name for p in packed.iterdir()] == ["experiments.tgz.part00"]
    assert tool.main(["export", "--dir", str(exp), "--to", str(folder), "--max-mib", "0.1"]) == 2
    assert "--packed compresses it" in one_error_line(capsys)
    assert tool.main(["export", "--dir", str(exp), "--to", str(folder)]) == 0
    assert tool.main(["unpack", "--dir", str(slot), "--archive", str(packed / "experiments.tgz")]) == 0

    def files(root):
        return {str(p.relative_to(root)): p.read_bytes() for p in root.rglob("*") if p.is_file()}

    unpacked, exported = files(slot), files(folder)
    assert unpacked.keys() == exported.keys()
    assert all(unpacked[name] == exported[name] for name in exported if name != ".carried.json")
    assert read_json(slot / ".carried.json")["files"] == read_json(folder / ".carried.json")["files"]
    capsys.readouterr()
    assert tool.main(["pack", "--dir", str(slot), "--archive", str(tmp_path / "out" / "exp.tgz")]) == 0
    assert "packed 0 changed files (0 deleted)" in capsys.readouterr().out
    # Exporting again replaces the packed copy, an earlier export's extra part included.
    (packed / "experiments.tgz.part01").write_bytes(b"an earlier, longer export")
    assert tool.main(["export", "--dir", str(exp), "--to", str(packed), "--packed"]) == 0
    assert [p.name for p in packed.iterdir()] == ["experiments.tgz.part00"]
    # Refused, nothing touched: a folder of other files, a call's returned files (parts of the
    # same name beside a log), a file.
    returned = tmp_path / "returned"
    returned.mkdir()
    for name in ("experiments.tgz.part00", "device.log"):
        (returned / name).write_bytes(b"returned")
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("mine")
    for dest in (tmp_path / "mine", returned):
        assert tool.main(["export", "--dir", str(exp), "--to", str(dest), "--packed"]) == 2
        assert "holds something other than an exported experiment" in one_error_line(capsys)
    assert sorted(p.name for p in returned.iterdir()) == ["device.log", "experiments.tgz.part00"]
    assert tool.main(["export", "--dir", str(exp), "--to", str(tmp_path / "mine" / "notes.txt")]) == 2
    assert "is a file, not a folder" in one_error_line(capsys)
    # An export unpacked into the experiment itself would make its chunks name the export's commit.
    assert tool.main(["unpack", "--dir", str(exp), "--archive", str(packed / "experiments.tgz")]) == 2
    assert "an export for a GPU machine" in one_error_line(capsys) and not (exp / ".carried.json").exists()


def test_restore_rebuilds_a_lost_folder_and_unfinished_runs_start_again(tmp_path, capsys):
    """The experiment folder is lost (only a report's results/ survived): `restore` rebuilds it;
    a partial run without its checkpoints starts again, its chunks kept as lost; the study of a
    finished N-LIMB run whose milestones are gone is blocked until `redo` runs that again."""
    exp, results = tmp_path / "exp", tmp_path / "docs" / "results"
    assert tool.main(["plan", "--dir", str(exp), "--profile", "tiny", "--terrains", "flat", "--seeds", "0"]) == 0
    state = read_json(exp / "state.json")
    chunk = {"index": 1, "start": "fresh", "commit": "c", "card": "CPU", "env_steps_before": 0, "wall_s": 5.0,
             "exit": 143, "ended": "stopped", "env_steps_after": 96}
    state["runs"]["flat/nlimb/s0"].update(status="done", env_steps=320, wall_s=9.0,
                                          chunks=[{**chunk, "ended": "finished", "env_steps_after": 320}])
    state["runs"]["flat/random-search/s0"].update(status="partial", env_steps=96, wall_s=5.0, chunks=[chunk])
    (results / "flat" / "nlimb-s0").mkdir(parents=True)
    (results / "flat" / "nlimb-s0" / "summary.json").write_text("{}")
    (results / "flat" / "random-search-s0").mkdir(parents=True)
    (results / "flat" / "random-search-s0" / "metrics.jsonl.gz").write_bytes(gzip.compress(b'{"iteration": 3, "env_steps": 96}\n'))
    (results / "figures").mkdir()
    (results / "figures" / "returns_flat.png").write_bytes(b"PNG")
    (results / "logs").mkdir()
    (results / "logs" / "flat_nlimb_s0.log.gz").write_bytes(gzip.compress(b"==== chunk 1\n"))
    (results / "state.json").write_text(json.dumps(state))

    assert tool.main(["restore", "--dir", str(exp), "--from", str(results)]) == 2  # exp holds one already
    assert "already holds" in one_error_line(capsys)
    assert tool.main(["restore", "--dir", str(tmp_path / "new"), "--from", str(tmp_path)]) == 2
    assert "no state.json" in one_error_line(capsys)
    assert not (tmp_path / "new").exists()

    new = tmp_path / "restored"
    assert tool.main(["restore", "--dir", str(new), "--from", str(results)]) == 0
    out = capsys.readouterr().out
    assert "flat/random-search/s0: its checkpoints are gone (96 env steps recorded)" in out
    assert "flat/generalization/s0 cannot start" in out and "redo --only flat/nlimb/s0" in out
    assert (new / "flat" / "nlimb-s0" / "summary.json").exists() and not (new / "figures").exists()
    # The report's gzipped metrics are the run's metrics.jsonl again.
    restored_metrics = new / "flat" / "random-search-s0" / "metrics.jsonl"
    assert restored_metrics.read_text() == '{"iteration": 3, "env_steps": 96}\n' and not restored_metrics.with_suffix(".jsonl.gz").exists()
    # So are its console logs, which the driver's next chunks append to.
    assert [p.name for p in (new / "logs").iterdir()] == ["flat_nlimb_s0.log"]
    assert (new / "logs" / "flat_nlimb_s0.log").read_text() == "==== chunk 1\n"
    runs = read_json(new / "state.json")["runs"]
    partial = runs["flat/random-search/s0"]
    assert partial["status"] == "pending" and partial["env_steps"] == 0 and partial["wall_s"] == 0
    assert partial["chunks"] == [] and partial["lost_chunks"] == [{**chunk, "lost": "checkpoints gone"}]
    assert runs["flat/nlimb/s0"]["status"] == "done"
    restored = tool.Experiment(new, state["protocol"], read_json(new / "state.json"))
    study = next(r for r in restored.runs if r["method"] == "generalization")
    assert restored.blocked(study) and restored.shown_status(study) == "blocked"

    assert tool.main(["redo", "--dir", str(new)]) == 2  # which runs?
    assert "needs --only" in one_error_line(capsys)
    assert tool.main(["redo", "--dir", str(new), "--only", "flat/nlimb"]) == 0
    runs = read_json(new / "state.json")["runs"]
    assert runs["flat/nlimb/s0"]["status"] == "pending" and runs["flat/nlimb/s0"]["lost_chunks"][0]["lost"] == "redo"
    assert not (new / "flat" / "nlimb-s0").exists()
    redone = tool.Experiment(new, state["protocol"], read_json(new / "state.json"))
    assert redone.blocked(study) and not redone.milestones_lost(study)  # it waits for its run again
    # The report's table of runs shows the study as `status` does, and a run yet to start keeps
    # no files in the results, not even an earlier report's.
    pending_source = new / "flat" / "random-search-s0"
    pending_source.mkdir(parents=True, exist_ok=True)
    (pending_source / "metrics.jsonl").write_text('{"iteration": 1, "env_steps": 32}\n')
    stale = tmp_path / "report" / "results" / "flat" / "random-search-s0" / "metrics.jsonl"
    stale.parent.mkdir(parents=True)
    stale.write_text("from an earlier report")
    assert tool.main(["report", "--dir", str(new), "--docs", str(tmp_path / "report")]) == 0
    assert "| flat/generalization/s0 | blocked |" in (tmp_path / "report" / "RESULTS.md").read_text()
    assert not stale.parent.exists()

    # The report keeps a finished N-LIMB run's milestones while its study waits, so a restore
    # brings the study back; once the study is done the copy goes.
    source, target = exp / "flat" / "nlimb-s0", results / "flat" / "nlimb-s0"
    (source / "checkpoints" / "milestones").mkdir(parents=True)
    (source / "checkpoints" / "milestones" / "ckpt_0000002.pt").write_bytes(b"milestone 2")
    (target / "checkpoints" / "milestones").mkdir(parents=True)
    (target / "checkpoints" / "milestones" / "ckpt_0000001.pt").write_bytes(b"stale")
    planned = tool.Experiment(exp, state["protocol"], copy.deepcopy(state))
    nlimb = next(r for r in planned.runs if r["key"] == "flat/nlimb/s0")
    # Unfinished, the run would start again on a restore: its milestones stay out (stale ones go).
    planned.state["runs"]["flat/nlimb/s0"]["status"] = "partial"
    tool.keep_milestones(planned, nlimb, source, target)
    assert not (target / "checkpoints").exists()
    planned.state["runs"]["flat/nlimb/s0"]["status"] = "done"
    (target / "checkpoints" / "milestones").mkdir(parents=True)
    (target / "checkpoints" / "milestones" / "ckpt_0000001.pt").write_bytes(b"stale")
    tool.keep_milestones(planned, nlimb, source, target)
    assert [p.name for p in (target / "checkpoints" / "milestones").iterdir()] == ["ckpt_0000002.pt"]
    (results / "state.json").write_text(json.dumps(planned.state))
    again = tmp_path / "again"
    assert tool.main(["restore", "--dir", str(again), "--from", str(results)]) == 0
    assert "cannot start" not in capsys.readouterr().out
    back = tool.Experiment(again, state["protocol"], read_json(again / "state.json"))
    assert not back.blocked(study) and (again / "flat" / "nlimb-s0" / "checkpoints" / "milestones" / "ckpt_0000002.pt").exists()
    planned.state["runs"]["flat/generalization/s0"]["status"] = "done"
    tool.keep_milestones(planned, nlimb, source, target)
    assert not (target / "checkpoints").exists()


def test_seeds_label_counts_unfinished_runs():
    """The returns figure's legend says how many seeds its curve averages, and how many of them
    are unfinished (a partial run's curve must not pass for a finished one)."""
    assert tool.seeds_label(2, 0) == "2 seeds"
    assert tool.seeds_label(1, 1) == "1 seed, 1 unfinished"
    assert tool.seeds_label(3, 2) == "3 seeds, 2 unfinished"


def test_export_limit_leaves_room_for_the_working_tree():
    """A GPU call carries 64 MiB, the working tree and the exported copy together: the copy's
    default limit is what the tree leaves, less 1 MiB spare (56 MiB without git)."""
    assert tool.export_limit_mib(10 * 2**20) == pytest.approx(53.0)
    assert tool.export_limit_mib(None) == 56.0
    tree = tool.travelling_tree_bytes()
    assert tree is None or 0 < tree < 64 * 2**20  # this checkout travels, so it fits


def test_design_anatomy_names_torso_limbs_and_joints():
    """The report's body plan: the torso is the root and every branching body, a limb a chain
    from the torso to a free end; joints are counted with their dofs."""
    # A root with two legs of two links, and a second torso link with two one-link legs.
    morphology = {"body_parent": [-1, 0, 1, 0, 3, 0, 5, 5],
                  "body_part": ["body", "limb", "limb", "limb", "limb", "body", "limb", "limb"],
                  "body_joint": ["", "hip", "knee", "hip", "knee", "spine", "hip", "hip"],
                  "dof_body": [1, 1, 2, 3, 3, 4, 5, 5, 5, 6, 6, 7, 7]}
    assert tool.design_anatomy(morphology) == (
        "torso of 2 links joined by spine; 4 limbs (2 of 1 link, 2 of 2 links); 13 dofs in "
        "4x hip (2 dofs each), 2x knee (1 dof each), 1x spine (3 dofs each); parts 2x body, 6x limb")
    assert tool.design_anatomy({"body_parent": [-1], "body_part": ["body"], "body_joint": [""], "dof_body": []}) == (
        "torso of 1 link; 0 limbs; 0 dofs; parts 1x body")


def test_set_aside_note_names_what_was_not_counted():
    chunk = {"commit": "1b339cdf4570fe49", "card": "NVIDIA H200", "env_steps_before": 0}
    record = {"lost_chunks": [{**chunk, "env_steps_after": 88, "lost": "redo"},
                              {**chunk, "env_steps_before": 88, "env_steps_after": 100, "lost": "redo"}]}
    assert tool.set_aside_note(record) == "; 100 env steps of earlier chunks (1b339cdf4570 on NVIDIA H200) set aside, not counted: redo"
    assert tool.set_aside_note({"lost_chunks": []}) == tool.set_aside_note({}) == ""


def test_equate_joins_two_codes_on_one_terrain_only(tmp_path, capsys):
    """A table whose runs come from two code digests is flagged as mixed, unless `equate`
    recorded tools/same_training.py's finding that the two train alike on its terrain; the
    finding holds for that terrain only, chains across records, and a failed or malformed
    check is refused with one line and records nothing."""
    exp_dir = tmp_path / "exp"
    assert tool.main(["plan", "--dir", str(exp_dir), "--profile", "tiny", "--terrains", "flat", "gaps",
                      "--seeds", "0", "1", "--generalization", "none"]) == 0
    state = read_json(exp_dir / "state.json")
    chunk = {"index": 1, "start": "fresh", "commit": "c0ffee", "card": "CPU", "env_steps_before": 0, "wall_s": 5.0,
             "exit": 0, "ended": "finished", "env_steps_after": 320}
    for terrain in ("flat", "gaps"):
        state["runs"][f"{terrain}/nlimb/s0"]["chunks"] = [{**chunk, "code": "aaaa"}]
        state["runs"][f"{terrain}/nlimb/s1"]["chunks"] = [{**chunk, "code": "bbbb"}]
    (exp_dir / "state.json").write_text(json.dumps(state))

    def where(terrain):
        exp = tool.Experiment(exp_dir, tool.Experiment.load_state(exp_dir)["protocol"], tool.Experiment.load_state(exp_dir))
        return tool.provenance(exp, [r for r in exp.runs if r["terrain"] == terrain and r["method"] == "nlimb"])

    assert "**mixed**" in where("flat") and "**mixed**" in where("gaps")
    check = tmp_path / "same.json"
    for bad, why in (({"terrain": "flat", "trees": {"this": "aaaa", "other": "bbbb"}, "cases": {}, "same": False},
                      "did not train alike"),
                     ({"terrain": "flat"}, "not a tools/same_training.py result"),
                     ({"terrain": "walls", "trees": {"this": "aaaa", "other": "bbbb"}, "cases": {"nlimb": {}},
                       "same": True}, "does not run")):
        check.write_text(json.dumps(bad))
        assert tool.main(["equate", "--dir", str(exp_dir), "--from", str(check)]) == 2
        assert why in one_error_line(capsys)
    assert "equivalent_codes" not in read_json(exp_dir / "state.json")

    check.write_text(json.dumps({"terrain": "flat", "trees": {"this": "bbbb", "other": "aaaa"},
                                 "cases": {"nlimb": {}, "ablation": {}}, "same": True}))
    assert tool.main(["equate", "--dir", str(exp_dir), "--from", str(check)]) == 0
    assert tool.main(["equate", "--dir", str(exp_dir), "--from", str(check)]) == 0  # recorded once
    assert len(read_json(exp_dir / "state.json")["equivalent_codes"]) == 1
    flat = where("flat")
    assert "**mixed**" not in flat and "aaaa and bbbb gave identical metrics" in flat and "ablation, nlimb" in flat
    assert "**mixed**" in where("gaps")  # found on Flat only
    exp = tool.Experiment(exp_dir, tool.Experiment.load_state(exp_dir)["protocol"], tool.Experiment.load_state(exp_dir))
    assert tool.equated(exp, {"aaaa", "bbbb"}, "flat", {"nlimb", "random-search"}) == []  # random-search unchecked
    for bad, why in (({"terrain": "flat", "trees": {"this": "aaaa", "other": "aaaa"}, "cases": {"nlimb": {}}, "same": True},
                      "two known digests"),
                     ({"terrain": "flat", "trees": {"this": "aaaa", "other": "bbbb"}, "cases": {}, "same": True},
                      "checked no case")):
        (tmp_path / "bad.json").write_text(json.dumps(bad))
        assert tool.main(["equate", "--dir", str(exp_dir), "--from", str(tmp_path / "bad.json")]) == 2
        assert why in one_error_line(capsys)

    # A third code joins through a second record that shares one of the two.
    state = read_json(exp_dir / "state.json")
    state["runs"]["flat/random-search/s0"]["chunks"] = [{**chunk, "code": "cccc"}]
    (exp_dir / "state.json").write_text(json.dumps(state))
    exp = tool.Experiment(exp_dir, state["protocol"], state)
    assert tool.equated(exp, {"aaaa", "bbbb", "cccc"}, "flat", {"nlimb"}) == []
    state["equivalent_codes"].append({"codes": ["bbbb", "cccc"], "terrain": "flat", "cases": ["nlimb"], "evidence": "x"})
    assert len(tool.equated(tool.Experiment(exp_dir, state["protocol"], state), {"aaaa", "bbbb", "cccc"}, "flat", {"nlimb"})) == 2


def test_redo_keeps_its_reason_with_the_set_aside_chunks(tmp_path, capsys):
    exp_dir = tmp_path / "exp"
    assert tool.main(["plan", "--dir", str(exp_dir), "--profile", "tiny", "--terrains", "gaps", "--seeds", "0",
                      "--generalization", "none"]) == 0
    state = read_json(exp_dir / "state.json")
    chunk = {"index": 1, "start": "fresh", "commit": "c0ffee", "card": "CPU", "env_steps_before": 0, "wall_s": 5.0,
             "exit": 0, "ended": "finished", "env_steps_after": 320}
    state["runs"]["gaps/nlimb/s0"].update(status="done", env_steps=320, wall_s=5.0, chunks=[chunk])
    (exp_dir / "state.json").write_text(json.dumps(state))
    assert tool.main(["redo", "--dir", str(exp_dir), "--only", "gaps", "--why", "the first gap was 2 m out"]) == 0
    record = read_json(exp_dir / "state.json")["runs"]["gaps/nlimb/s0"]
    assert record["status"] == "pending" and record["lost_chunks"][0]["lost"] == "redo: the first gap was 2 m out"
    assert tool.set_aside_note(record).endswith("set aside, not counted: redo: the first gap was 2 m out")


def test_a_long_provenance_footer_stays_inside_its_figure():
    """A terrain whose runs span many commits and codes has a footer longer than the figure is
    wide: it wraps, and the plot makes room for every line."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    footer = "nlimb flat: commit " + ", ".join(f"{i:012x}" for i in range(8)) + "; code c7a0e18b81b01cb5, " \
             "f0f374436c758280; card NVIDIA H100 80GB HBM3, NVIDIA H200"
    fig, ax = tool.figure_axes("title", footer)
    ax.plot([0, 1], [0, 1])
    ax.set_xlabel("environment steps")
    tool.layout_above_footer(fig)
    renderer = FigureCanvasAgg(fig).get_renderer()
    text = fig.texts[0].get_window_extent(renderer)
    width = fig.get_size_inches()[0] * fig.dpi
    assert fig.footer_lines > 1 and 0 <= text.x0 and text.x1 <= width
    assert ax.get_tightbbox(renderer).y0 > text.y1  # the axis label sits above it, not on it
