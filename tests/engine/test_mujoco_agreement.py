"""Agreement with MuJoCo C: sampled designs settle to the same pose in both engines.

Each design starts at its rest pose (hinges at 0, lowest point 1 cm above Flat) and settles for
3 s with zero actions: in nlimb all designs at once, one env each, and in MuJoCo one model each
through the MJCF export, with the same engine settings (timestep, gravity, contact and limit
gains, friction; see :mod:`nlimb.engine.mjcf`). With zero torques a robot folds onto its
passive springs and limits and comes to rest where friction holds it, so the settled pose
checks the two engines' contact laws together with the robot. Many designs settle onto their
body, where the pose hardly depends on joint parameters: tests/engine/test_mjcf.py checks those one
by one. Settling longer does not help: some designs rest on a slowly tipping balance and start
to fall between 3 and 10 s in one engine or both. A design still moving in MuJoCo at 3 s (root
faster than 1 cm/s) is left out, at most two of them (one of 32 today). Designs known to settle
differently are listed with their reason in ``KNOWN_DISAGREEMENTS``; every other sampled design
must agree.
"""

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

from engine_helpers import make_sim, set_state  # noqa: E402

from nlimb.engine.mjcf import build_mjcf  # noqa: E402
from nlimb.engine.simulator import SimConfig  # noqa: E402
from nlimb.grammar import load_grammar  # noqa: E402

SEEDS = range(32)
SETTLE_TIME = 3.0  # s
HEIGHT_TOL = 0.01  # m, settled root height
ANGLE_TOL = 5.0  # deg, settled root orientation
# A design whose root still moves faster than this in MuJoCo at SETTLE_TIME has not settled there,
# so its pose at that time is no resting pose to compare; at most MAX_UNSETTLED of them.
SETTLED_SPEED = 0.01  # m/s
MAX_UNSETTLED = 2
# Designs the engines settle differently, with the reason: excluded from the agreement by id, and
# checked to still disagree, so that the list only shrinks.
KNOWN_DISAGREEMENTS = {
    # A hexapod standing on sprung elbows, at rest in both engines at 3 s: nlimb 10.1 mm lower
    # (elbows 0.07 rad more bent). The engine's pose depends on its contact damping ratio (zeta
    # 1 or 2: within 3 mm of MuJoCo; friction springs off: 11 mm above MuJoCo), MuJoCo's does not
    # (its uncapped zeta = 5 at 1/64 of the step: 1 mm from the capped one), so the feet's slide
    # while settling, not the export, decides it.
    "06ffd4d232b135b4": "nlimb's settled pose depends on contact_damping_ratio",
}


def rotation_angle(q_xyzw, q_wxyz) -> float:
    """The angle [deg] of the rotation between two orientations."""
    a = np.asarray(q_xyzw, float) / np.linalg.norm(q_xyzw)
    b = np.asarray([q_wxyz[1], q_wxyz[2], q_wxyz[3], q_wxyz[0]], float) / np.linalg.norm(q_wxyz)
    return float(np.degrees(2 * np.arccos(min(1.0, abs(a @ b)))))


@pytest.fixture(scope="module")
def settled():
    """Per design: (id, nlimb height, MuJoCo height, height difference [m], angle [deg], MuJoCo root speed [m/s])."""
    grammar = load_grammar("hexapod")
    designs = [grammar.sample(seed=s) for s in SEEDS]
    config = SimConfig()
    sim = make_sim(designs, config)
    morphs = [d.morphology for d in designs]
    set_state(sim, root_pos=[[0.0, 0.0, m.rest_root_height] for m in morphs], root_rot=[m.body_joint_quat[0] for m in morphs])
    for _ in range(int(round(SETTLE_TIME / config.control_dt))):
        sim.step()
    ours_pos, ours_rot = sim.state.root_pos.numpy(), sim.state.root_rot.numpy()
    rows = []
    for e, d in enumerate(designs):
        model = mujoco.MjModel.from_xml_string(build_mjcf(d, config))
        data = mujoco.MjData(model)  # qpos0 is the rest pose the MJCF was written at
        for _ in range(int(round(SETTLE_TIME / model.opt.timestep))):
            mujoco.mj_step(model, data)
        assert np.all(np.isfinite(data.qpos)), f"MuJoCo diverged on design {d.id}"
        rows.append((d.id, float(ours_pos[e, 2]), float(data.qpos[2]), float(ours_pos[e, 2] - data.qpos[2]),
                     rotation_angle(ours_rot[e], data.qpos[3:7]), float(np.linalg.norm(data.qvel[:3]))))
    return rows


def report(rows) -> str:
    return "\n".join(f"  {i}: nlimb {h:.3f} m, MuJoCo {hm:.3f} m, dz {dz * 1000:+.0f} mm, angle {a:.1f} deg"
                     for i, h, hm, dz, a, _ in rows)


def disagrees(row) -> bool:
    return abs(row[3]) > HEIGHT_TOL or row[4] > ANGLE_TOL


def test_settled_poses_agree_with_mujoco(settled):
    unsettled = [r for r in settled if r[5] > SETTLED_SPEED]
    assert len(unsettled) <= MAX_UNSETTLED, f"{len(unsettled)} designs still move in MuJoCo:\n{report(unsettled)}"
    compared = [r for r in settled if r[5] <= SETTLED_SPEED and r[0] not in KNOWN_DISAGREEMENTS]
    bad = [r for r in compared if disagrees(r)]
    assert not bad, f"{len(bad)} of {len(compared)} designs settle differently:\n{report(bad)}"


def test_known_disagreements_are_still_sampled_and_still_disagree(settled):
    """Each known disagreement is still one: once the engines agree on it, drop it from the list."""
    known = [r for r in settled if r[0] in KNOWN_DISAGREEMENTS]
    assert len(known) == len(KNOWN_DISAGREEMENTS), "a known disagreement is no longer sampled"
    agreeing = [r for r in known if not disagrees(r)]
    assert not agreeing, f"now agreeing, remove from KNOWN_DISAGREEMENTS:\n{report(agreeing)}"
