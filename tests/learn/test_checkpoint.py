"""Checkpoints written in the background: the moment of save() is what lands on disk, at most
one write is in flight, old ones are pruned, and a failed write raises in the training thread."""

import threading

import pytest
import torch

from nlimb.learn import checkpoint as ckpt
from nlimb.learn.checkpoint import CheckpointWriter, list_checkpoints, load_checkpoint


def test_writer_saves_the_state_at_save_time_and_prunes(tmp_path, monkeypatch):
    trained_on = threading.Event()
    serialize = ckpt._serialize

    def serialize_after_training_moved_on(iteration, state):
        assert trained_on.wait(10)
        return serialize(iteration, state)

    monkeypatch.setattr(ckpt, "_serialize", serialize_after_training_moved_on)
    writer = CheckpointWriter(tmp_path, keep=2)
    weights, history = torch.zeros(4), []
    for iteration in range(1, 4):
        weights += 1.0
        history.append(iteration)
        trained_on.clear()
        writer.save(iteration, {"weights": weights, "history": history})
        weights += 100.0  # training goes on while the file is written
        history.append(-1)
        trained_on.set()
    writer.wait()
    assert [p.name for p in list_checkpoints(tmp_path)] == ["ckpt_0000002.pt", "ckpt_0000003.pt"]
    state = load_checkpoint(tmp_path)
    assert state["iteration"] == 3
    assert torch.equal(state["weights"], torch.full((4,), 203.0))
    assert state["history"] == [1, -1, 2, -1, 3]


def test_one_write_in_flight(tmp_path, monkeypatch):
    """save() waits for the previous write, so checkpoints land in order."""
    release, started, order = threading.Event(), threading.Event(), []
    store = ckpt._store

    def slow_store(path, data, run_dir, keep):
        started.set()
        if path.name == "ckpt_0000001.pt":
            assert release.wait(10)
        store(path, data, run_dir, keep)
        order.append(path.name)

    monkeypatch.setattr(ckpt, "_store", slow_store)
    writer = CheckpointWriter(tmp_path, keep=5)
    writer.save(1, {"x": 1})
    assert started.wait(10)
    assert not list_checkpoints(tmp_path)  # still in flight
    second = threading.Thread(target=writer.save, args=(2, {"x": 2}))
    second.start()
    second.join(0.2)
    assert second.is_alive()  # blocked behind the first write
    release.set()
    second.join(10)
    writer.wait()
    assert order == ["ckpt_0000001.pt", "ckpt_0000002.pt"]


def test_failed_write_raises_from_wait(tmp_path):
    blocker = tmp_path / "run"
    blocker.write_text("a file where the run folder should be")
    writer = CheckpointWriter(blocker, keep=2)
    writer.save(1, {"x": 1})
    writer.close()  # cleanup never raises
    with pytest.raises(OSError):
        writer.wait()
    writer.wait()  # the error is reported once
