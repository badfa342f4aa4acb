"""Agreement with MuJoCo C: sampled designs settle to the same pose in both engines.

Each design starts at its rest pose (hinges at 0, lowest point 1 cm above Flat) and settles for
3 s with zero actions: in nlimb all designs at once, one env each, and in MuJoCo one model each
through the MJCF export, with the same engine settings (timestep, gravity, contact and limit
gains, friction; see :mod:`nlimb.engine.mjcf`). With zero torques a robot folds onto its
passive springs and limits and comes to rest where friction holds it, so the settled pose
checks the two engines' contact laws together with the robot. Many designs settle onto their
body, where the pose hardly depends on joint parameters: tests/test_mjcf.py checks those one
by one.
"""

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

from engine_helpers import make_sim, set_state  # noqa: E402
from nlimb.engine.mjcf import build_mjcf  # noqa: E402
from nlimb.engine.simulator import SimConfig  # noqa: E402
from nlimb.grammar import load_grammar  # noqa: E402

SEEDS = range(16)
SETTLE_TIME = 3.0  # s
HEIGHT_TOL = 0.01  # m, settled root height
ANGLE_TOL = 5.0  # deg, settled root orientation


def rotation_angle(q_xyzw, q_wxyz) -> float:
    """The angle [deg] of the rotation between two orientations."""
    a = np.asarray(q_xyzw, float) / np.linalg.norm(q_xyzw)
    b = np.asarray([q_wxyz[1], q_wxyz[2], q_wxyz[3], q_wxyz[0]], float) / np.linalg.norm(q_wxyz)
    return float(np.degrees(2 * np.arccos(min(1.0, abs(a @ b)))))


@pytest.fixture(scope="module")
def settled():
    """Per design: (id, nlimb height, MuJoCo height, height difference [m], angle [deg])."""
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
                     rotation_angle(ours_rot[e], data.qpos[3:7])))
    return rows


def report(rows) -> str:
    return "\n".join(f"  {i}: nlimb {h:.3f} m, MuJoCo {hm:.3f} m, dz {dz * 1000:+.0f} mm, angle {a:.1f} deg"
                     for i, h, hm, dz, a in rows)


@pytest.mark.xfail(strict=False, reason="today's contacts bounce (restitution ~0.4 against MuJoCo's ~0), which "
                                        "tips some designs into another resting pose; the physics helper's "
                                        "non-bouncing contact law is meant to close this (issue 17)")
def test_settled_poses_agree_with_mujoco(settled):
    bad = [r for r in settled if abs(r[3]) > HEIGHT_TOL or r[4] > ANGLE_TOL]
    assert not bad, f"{len(bad)} of {len(settled)} designs settle differently:\n{report(bad)}"

