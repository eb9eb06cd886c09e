"""The evaluation's metrics on hand-made cases: contact agreement, pose errors, the rank of the
first correct grasp, the paper's cells and what the tables say about failing cells."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import mujoco
import numpy as np
import pytest

from pipeline.evaluate import (
    Correctness,
    EvalParams,
    EvalSetup,
    contact_agreement,
    first_correct_rank,
    grasp_contacts,
    pose_errors,
    table_one_cells,
    table_two_cells,
    tables_csv,
    tables_markdown,
)
from pipeline.errors import InputError
from pipeline.geometry import nearest_part
from pipeline.grasps import GraspSet
from pipeline.hands import load_hand


@pytest.fixture(scope="module")
def allegro():
    return load_hand("allegro")


def _grasps(hand, palm_pos, palm_quat=None, dofs=None) -> GraspSet:
    palm_pos = np.atleast_2d(palm_pos)
    m = len(palm_pos)
    palm_quat = np.tile([1.0, 0, 0, 0], (m, 1)) if palm_quat is None else np.atleast_2d(palm_quat)
    dofs = np.tile(hand.eigengrasp_origin, (m, 1)) if dofs is None else np.atleast_2d(dofs)
    return GraspSet(hand=hand.name, object="box", intent="use", joint_names=hand.joint_names,
                    dof_names=hand.dof_names, palm_pos=palm_pos, palm_quat=palm_quat,
                    joints=hand.joints_from_dofs(dofs), dofs=dofs)


def _points_on_hand(hand, grasp: GraspSet, offset_m: float) -> np.ndarray:
    """Points ``offset_m`` outside the surface of every collision sphere/capsule/box centre."""
    data = mujoco.MjData(hand.model)
    data.qpos[:] = hand.qpos(grasp.palm_pos[0], grasp.palm_quat[0], grasp.joints[0])
    mujoco.mj_kinematics(hand.model, data)
    points = []
    for geom in hand.collision_geom_ids:
        # Along the geom's local x axis, out of its surface: a box's half-size, a capsule's radius.
        size = hand.model.geom_size[geom]
        axis = data.geom_xmat[geom].reshape(3, 3)[:, 0]
        points.append(data.geom_xpos[geom] + (size[0] + offset_m) * axis)
    return np.array(points)


# --- contact agreement ----------------------------------------------------------------


def test_precision_and_recall_on_constructed_sets():
    demo = np.array([1, 1, 1, 1, 0, 0, 0, 0], dtype=bool)
    contacts = np.array([
        [1, 1, 1, 1, 0, 0, 0, 0],  # the demonstration itself
        [1, 1, 0, 0, 0, 0, 0, 0],  # half of it, nothing else
        [1, 1, 0, 0, 1, 1, 0, 0],  # half of it and as much elsewhere
        [0, 0, 0, 0, 1, 1, 1, 1],  # all elsewhere
        [0, 0, 0, 0, 0, 0, 0, 0],  # touches nothing
    ], dtype=bool)
    precision, recall = contact_agreement(contacts, demo)
    np.testing.assert_allclose(precision, [1.0, 1.0, 0.5, 0.0, 0.0])
    np.testing.assert_allclose(recall, [1.0, 0.5, 0.5, 0.0, 0.0])


def test_a_grasp_touches_points_at_its_surface_and_not_beyond_the_distance(allegro):
    grasp = _grasps(allegro, [0.0, 0.0, 0.0])
    near = _points_on_hand(allegro, grasp, 0.004)
    far = _points_on_hand(allegro, grasp, 0.05)
    touched = grasp_contacts(allegro, grasp, np.vstack([near, far]), 0.005)[0]
    # Points 4 mm off a geom's face are within 5 mm of the hand; 5 cm off may still be near
    # another geom, but not all of them.
    assert touched[: len(near)].all()
    assert not touched[len(near):].all()
    moved = _grasps(allegro, [1.0, 0.0, 0.0])
    assert not grasp_contacts(allegro, moved, near, 0.005).any()


def test_the_demonstration_agrees_with_itself_and_a_distant_grasp_not_at_all(allegro):
    demo = _grasps(allegro, [0.0, 0.0, 0.0])
    points = _points_on_hand(allegro, demo, 0.003)
    others = _grasps(allegro, [[0.0, 0.0, 0.0], [0.3, 0.0, 0.0]])
    judge = Correctness(allegro, allegro, demo, points, EvalParams())
    demo_contacts = judge.demo_contacts
    assert demo_contacts.all()
    precision, recall = contact_agreement(grasp_contacts(allegro, others, points, 0.005), demo_contacts)
    np.testing.assert_allclose(precision, [1.0, 0.0])
    np.testing.assert_allclose(recall, [1.0, 0.0])
    assert judge.judge(others, "contact", demo_contacts)(np.array([0, 1])).tolist() == [True, False]


# --- pose -----------------------------------------------------------------------------


def test_pose_errors_measure_palm_distance_rotation_angle_and_joint_rms(allegro):
    demo = _grasps(allegro, [0.1, 0.0, 0.0])
    half = np.deg2rad(30.0) / 2
    dofs = np.tile(allegro.eigengrasp_origin, (3, 1))
    dofs[2] += 0.1
    grasps = _grasps(allegro, [[0.1, 0.0, 0.0], [0.1, 0.03, 0.04], [0.1, 0.0, 0.0]],
                     palm_quat=[[1, 0, 0, 0], [-1, 0, 0, 0], [np.cos(half), 0, 0, np.sin(half)]],
                     dofs=dofs)
    distance, angle, joint_rms = pose_errors(grasps, demo)
    np.testing.assert_allclose(distance, [0.0, 0.05, 0.0], atol=1e-12)
    np.testing.assert_allclose(np.rad2deg(angle), [0.0, 0.0, 30.0], atol=1e-6)  # -q is q
    np.testing.assert_allclose(joint_rms, [0.0, 0.0, 0.1], atol=1e-12)
    correct = Correctness(allegro, allegro, demo, np.zeros((1, 3)), EvalParams())
    # 5 cm away: no; 30 deg off: no; identical: yes.
    assert correct.judge(grasps, "pose", np.zeros(1, bool))(np.arange(3)).tolist() == [True, False, False]


def test_pose_needs_the_same_hand(allegro):
    menagerie_like = GraspSet(hand="other", object="box", intent="use", joint_names=["a"],
                              dof_names=["a"], palm_pos=[[0, 0, 0]], palm_quat=[[1, 0, 0, 0]],
                              joints=[[0.0]], dofs=[[0.0]])
    with pytest.raises(InputError, match="same hand"):
        pose_errors(_grasps(allegro, [0, 0, 0]), menagerie_like)


# --- first correct rank ---------------------------------------------------------------


def test_first_correct_rank_follows_the_order_and_stops_at_the_first_hit():
    correct = np.zeros(100, dtype=bool)
    correct[[17, 60]] = True
    seen = []

    def judge(index):
        seen.extend(index.tolist())
        return correct[index]

    order = np.arange(100)[::-1]  # 99, 98, ...: grasp 60 is at rank 40
    assert first_correct_rank(order, judge, chunk=8) == 40
    assert len(seen) == 40  # five chunks of 8, nothing after the hit
    assert first_correct_rank(np.arange(100), lambda i: correct[i], chunk=8) == 18
    assert first_correct_rank(np.arange(100), lambda i: np.zeros(len(i), bool)) is None


# --- the paper's cells ----------------------------------------------------------------


def test_table_one_cell_holds_or_fails_on_the_means():
    records = [
        {"table": "I", "object": "a", "hand": "allegro", "intent": "use", "contactgrasp": 0.01,
         "contact_energy": 0.30},
        {"table": "I", "object": "b", "hand": "allegro", "intent": "use", "contactgrasp": 0.20,
         "contact_energy": 0.10},
        {"table": "I", "object": "a", "hand": "barrett", "intent": "use", "contactgrasp": 0.40,
         "contact_energy": 0.10},
        {"table": "I-retarget", "object": "a", "hand": "human20-allegro", "intent": "use",
         "contactgrasp": 0.01, "retarget": 0.5},
    ]
    cells = {c["hand"]: c for c in table_one_cells(records, ["allegro", "barrett"], ["use"])}
    assert cells["allegro"]["claim_holds"] and cells["allegro"]["objects_holding"] == 1
    assert cells["allegro"]["contactgrasp"] == pytest.approx(0.105)
    assert cells["allegro"]["paper_contactgrasp"] == -0.06 and cells["allegro"]["paper_baseline"] == 0.32
    assert not cells["barrett"]["claim_holds"]
    assert cells["human20-allegro"]["baseline"] == "retargeting" and cells["human20-allegro"]["claim_holds"]


def test_table_two_counts_a_missing_correct_grasp_behind_all_of_d():
    def record(obj, residual, energy):
        return {"table": "II", "object": obj, "hand": "allegro", "intent": "use", "criterion": "contact",
                "n_grasps": 100, "rank_residual": residual, "rank_contact_energy": energy}

    cells = table_two_cells([record("a", 2, None), record("b", 4, 50), record("c", None, 30)],
                            ["allegro"], ["use"])
    (cell,) = cells
    assert cell["median_rank_residual"] == 4  # ranks 2, 4, 101
    assert cell["median_rank_contact_energy"] == 50  # ranks 101, 50, 30
    assert cell["median_percentile_residual"] == pytest.approx(4.0)
    assert cell["found_residual"] == 2 and cell["found_contact_energy"] == 2
    assert cell["claim_holds"]
    (failing,) = table_two_cells([record("a", None, 3)], ["allegro"], ["use"])
    assert not failing["claim_holds"]


def test_csv_has_the_command_and_one_row_per_cell_failures_included():
    one = table_one_cells([{"table": "I", "object": "a", "hand": "barrett", "intent": "use",
                            "contactgrasp": 0.4, "contact_energy": 0.1}], ["barrett"], ["use"])
    two = table_two_cells([{"table": "II", "object": "a", "hand": "barrett", "intent": "use",
                            "criterion": "contact", "n_grasps": 10, "rank_residual": 1,
                            "rank_contact_energy": 9}], ["barrett"], ["use"])
    text = tables_csv(one, two, "contactgrasp eval a")
    assert text.splitlines()[0] == "# command: contactgrasp eval a"
    rows = list(csv.DictReader(io.StringIO("\n".join(text.splitlines()[1:]))))
    assert [(r["table"], r["claim_holds"]) for r in rows] == [("I", "False"), ("II", "True")]
    assert rows[1]["paper_contactgrasp"] == "6" and rows[1]["paper_baseline"] == "2362"


def test_markdown_states_the_command_the_criteria_and_lists_failing_cells(tmp_path):
    from pipeline.params import Params

    one = table_one_cells([{"table": "I", "object": "a", "hand": "barrett", "intent": "use",
                            "contactgrasp": 0.4, "contact_energy": 0.1}], ["barrett"], ["use"])
    setup = EvalSetup(objects=("a",), hands=("barrett",), intents=("use",), demo_hand="human20",
                      retarget_to=(), runs_dir=tmp_path, params=Params(), eval_params=EvalParams())
    from pipeline.evaluate import Failure

    failure = Failure("spec", "knife", "human20", "use", "sample: no grasp of hand 'human20' passed")
    text = tables_markdown(setup, one, [], [], "contactgrasp eval a --n-approach-points 4", [failure])
    assert "`contactgrasp eval a --n-approach-points 4`" in text
    assert "within 2 cm and 20 deg" in text and "precision >= 0.5" in text
    assert "**FAILS**" in text
    assert "- Table I, Barrett (barrett), use, contact energy" in text
    assert "- spec: knife / human20 / use: sample: no grasp of hand 'human20' passed" in text


def test_eval_command_line_parses_scale_and_bounds():
    import tyro

    from pipeline.evaluate import Eval

    command = tyro.cli(Eval, args=["mug", "knife", "--hands", "allegro", "barrett", "--intents", "use",
                                   "--n-approach-points", "4", "--min-recall", "0.3"])
    assert command.objects == ("mug", "knife")
    assert command.hands == ("allegro", "barrett") and command.intents == ("use",)
    assert command.n_approach_points == 4 and command.min_recall == 0.3
    assert command.runs_dir == Path("runs/eval") and command.out == Path("reports/paper_tables")


def test_eval_refuses_a_retargeting_target_before_running_anything(tmp_path):
    """Barrett's fingers take no human finger role: the retargeting rows cannot be made, and
    eval says so at once instead of after every spec and demo run (minutes)."""
    from pipeline.cli import main

    runs = tmp_path / "eval"
    code = main(["eval", "mug", "--hands", "barrett", "--intents", "use", "--retarget-to", "barrett",
                 "--runs-dir", str(runs), "--out", str(tmp_path / "tables")])
    assert code == 2
    assert not runs.exists() and not list(tmp_path.glob("tables*"))


# --- L_grasp, the optimizer's contact term, on hand-made maps -------------------------


def _open_allegro(allegro, palm_pos=(0.0, 0.0, 0.0)) -> GraspSet:
    return _grasps(allegro, list(palm_pos), dofs=allegro.open_dofs())


def _tip_and_palm_points(allegro):
    """Points on the open hand's surface: the four fingertip caps (outward along the finger)
    and a 3 x 3 grid on the palm face (outward +x); no other part lies near either."""
    grasp = _open_allegro(allegro)
    data = mujoco.MjData(allegro.model)
    data.qpos[:] = allegro.qpos(grasp.palm_pos[0], grasp.palm_quat[0], grasp.joints[0])
    mujoco.mj_kinematics(allegro.model, data)
    tips, tip_normals = [], []
    for geom in allegro.collision_geom_ids:
        if allegro.model.geom_type[geom] == mujoco.mjtGeom.mjGEOM_CAPSULE:
            radius, half = allegro.model.geom_size[geom][:2]
            axis = data.geom_xmat[geom].reshape(3, 3)[:, 2]
            tips.append(data.geom_xpos[geom] + (half + radius) * axis)
            tip_normals.append(-axis)  # the object's outward normal faces the hand
    y, z = np.meshgrid([-0.02, 0.0, 0.02], [-0.03, -0.045, -0.06])
    palm = np.stack([np.full(y.size, 0.0111), y.ravel(), z.ravel()], axis=1)
    return np.array(tips), np.array(tip_normals), palm, np.tile([-1.0, 0.0, 0.0], (len(palm), 1))


def _contact_map(points, normals, labels):
    from pipeline.contact import ContactMap

    labels = np.asarray(labels, dtype=np.int8)
    return ContactMap(points=np.asarray(points), normals=np.asarray(normals),
                      values=(labels > 0).astype(float), labels=labels, intent="use", source="test map")


def test_l_grasp_is_minimal_when_the_hand_touches_exactly_the_attractive_points(allegro):
    from pipeline.evaluate import score_l_grasp
    from pipeline.params.optimize import OptimizeParams

    tips, tip_normals, _, _ = _tip_and_palm_points(allegro)
    contact_map = _contact_map(tips, tip_normals, np.ones(len(tips)))
    grasps = GraspSet.from_records([_open_allegro(allegro, p).record(0) for p in
                                    [(0, 0, 0), (0.0, 0.0, -0.01), (0.0, 0.0, -0.03)]])
    values = score_l_grasp(allegro, contact_map, grasps, OptimizeParams(), 0)
    assert values[0] == pytest.approx(0.0, abs=1e-12)  # L_grasp >= 0: the minimum
    # Pulled back 1 cm and 3 cm: each point costs lambda_a / N_a times its squared distance
    # to the hand (all within the 5 cm attraction distance), so farther costs more.
    lambda_a = OptimizeParams().lambda_a
    data = mujoco.MjData(allegro.model)
    for i in (1, 2):
        data.qpos[:] = allegro.qpos(grasps.palm_pos[i], grasps.palm_quat[i], grasps.joints[i])
        mujoco.mj_kinematics(allegro.model, data)
        dist, *_ = nearest_part(allegro.model, data, allegro.collision_geom_ids, tips)
        assert np.all(dist < 0.05) and dist.max() > 0.005
        assert values[i] == pytest.approx(lambda_a / len(tips) * np.sum(dist ** 2), rel=1e-6)
    assert 0.0 < values[1] < values[2]


def test_l_grasp_of_a_far_grasp_is_the_truncation_value(allegro):
    """Beyond the attraction distance d_a (Allegro card: 5 cm) an attractive point's residual
    is truncated at d_a, so every far grasp scores sum_i w_a d_a^2 = lambda_a d_a^2, the
    largest value the attractive term takes, and repulsive points cost nothing."""
    from pipeline.evaluate import score_l_grasp
    from pipeline.params.optimize import OptimizeParams
    from pipeline.tasks import HandGeometry

    params = OptimizeParams()
    attract_distance = HandGeometry.from_hand(allegro, params).attract_distance_m
    assert attract_distance == pytest.approx(0.05)
    tips, tip_normals, palm, palm_normals = _tip_and_palm_points(allegro)
    contact_map = _contact_map(np.vstack([tips, palm]), np.vstack([tip_normals, palm_normals]),
                               np.r_[np.ones(len(tips)), -np.ones(len(palm))])
    grasps = GraspSet.from_records([_open_allegro(allegro, p).record(0) for p in
                                    [(0.3, 0.0, 0.0), (1.0, 0.0, 0.0), (0.0, -2.0, 5.0), (0, 0, -0.03)]])
    values = score_l_grasp(allegro, contact_map, grasps, params, 0)
    truncation = params.lambda_a * attract_distance ** 2
    np.testing.assert_allclose(values[:3], truncation, rtol=1e-12)
    assert values[3] < truncation  # within reach: lower than any far grasp


def test_l_grasp_charges_repulsive_points_the_hand_touches(allegro):
    """A repulsive point on the palm face, touched (SDF = 0), costs w_r d_r^2 = lambda_r / N_a d_r^2."""
    from pipeline.evaluate import score_l_grasp
    from pipeline.params.optimize import OptimizeParams

    params = OptimizeParams()
    tips, tip_normals, palm, palm_normals = _tip_and_palm_points(allegro)
    contact_map = _contact_map(np.vstack([tips, palm]), np.vstack([tip_normals, palm_normals]),
                               np.r_[np.ones(len(tips)), -np.ones(len(palm))])
    (value,) = score_l_grasp(allegro, contact_map, _open_allegro(allegro), params, 0)
    expected = len(palm) * params.lambda_r / len(tips) * params.repulse_distance_m ** 2
    assert value == pytest.approx(expected, rel=1e-6)


# --- the whole harness, CI-sized ------------------------------------------------------

SMALL = {
    "prepare": {"coacd_max_parts": 4, "coacd_mcts_iterations": 10, "coacd_resolution": 200,
                "sdf_resolution": 32},
    "sample": {"n_approach_points": 1, "n_steps": 40, "min_grasps": 8, "max_approach_points": 1},
    "optimize": {"max_iterations": 8},
}


@pytest.mark.slow
def test_eval_end_to_end_on_one_object(tmp_path):
    """Spec runs, demonstration maps, ground-truth runs with their own seeds, both tables."""
    from pipeline.evaluate import (
        demo_intent, evaluate_main, ranking_order, score_l_grasp, table_two_records,
    )
    from pipeline.contact import ContactMap
    from pipeline.params import Params

    params = Params().with_overrides(SMALL)
    kwargs = dict(objects=("cell_phone",), hands=("allegro",), intents=("use",), demo_hand="human20",
                  retarget_to=("allegro",), runs_dir=tmp_path / "eval", params=params, seed=0)
    md_path, csv_path = evaluate_main(out=tmp_path / "tables", command="contactgrasp eval test", **kwargs)
    text = md_path.read_text()
    assert "`contactgrasp eval test`" in text and csv_path.read_text().startswith("# command: contactgrasp eval test")
    rows = list(csv.DictReader(io.StringIO("\n".join(csv_path.read_text().splitlines()[1:]))))
    cells = {(r["table"], r["hand"], r["baseline"], r["criterion"]): r for r in rows}

    # Table I: ContactGrasp's value is the top residual grasp's L_grasp; the baseline's is the
    # optimizer's L_grasp of the lowest-energy grasp of D as sampled.
    spec = tmp_path / "eval" / "spec" / "cell_phone"
    ranked = GraspSet.load(spec / "allegro" / "use" / "rank" / "grasps.npz")
    sampled = GraspSet.load(spec / "allegro" / "sample" / "grasps.npz")
    contact_map = ContactMap.load(spec / "contact" / "use" / "contact_map.npz")
    first = cells[("I", "allegro", "contact energy", "")]
    assert float(first["ours_contactgrasp"]) == pytest.approx(ranked.scores["l_grasp"][0], rel=1e-5)
    best_energy = int(ranking_order(sampled.scores["contact_energy"])[0])
    expected = score_l_grasp(load_hand("allegro"), contact_map, sampled.subset([best_energy]),
                             params.optimize, 0)[0]
    assert float(first["ours_baseline"]) == pytest.approx(expected, rel=1e-5, abs=1e-12)
    assert first["paper_contactgrasp"] == "-0.06" and first["paper_baseline"] == "0.32"
    assert ("I", "human20-allegro", "retargeting", "") in cells

    # The ground-truth run: its own seed, the demo map, the prepare folder shared (not rerun).
    demo_root = tmp_path / "eval" / "demo_allegro" / "cell_phone"
    seeds = json.loads((demo_root / "allegro" / "sample" / "manifest.json").read_text())["inputs"]["extra"]
    assert seeds["seed"] == 1
    assert (json.loads((demo_root / "prepare" / "manifest.json").read_text())["output_hash"]
            == json.loads((spec / "prepare" / "manifest.json").read_text())["output_hash"])
    demo_manifest = json.loads((demo_root / "contact" / demo_intent("use") / "manifest.json").read_text())
    assert demo_manifest["info"]["source"] == "demo"
    assert demo_manifest["info"]["path"].endswith("human20/use/rank/top/grasp_000.json")

    # Table II: the grasp at the reported rank is correct and none ranked above it is.
    from pipeline.evaluate import Correctness, EvalSetup, EvalParams, demo_path
    from pipeline.grasps import read_grasp_json

    setup = EvalSetup(demo_hand="human20", eval_params=EvalParams(), workers=1,
                      **{k: v for k, v in kwargs.items() if k not in ("demo_hand",)})
    (record,) = table_two_records(setup)
    demo = GraspSet.from_records([read_grasp_json(demo_path(setup, "cell_phone", "use"))])
    points = ContactMap.load(demo_root / "contact" / demo_intent("use") / "contact_map.npz").points
    judge = Correctness(load_hand("allegro"), load_hand("human20"), demo, points, EvalParams())
    demo_ranked = GraspSet.load(demo_root / "allegro" / demo_intent("use") / "rank" / "grasps.npz")
    correct = judge.judge(demo_ranked, "contact", judge.demo_contacts)(np.arange(len(demo_ranked)))
    rank = record["rank_residual"]
    if rank is None:
        assert not correct.any()
    else:
        assert correct[rank - 1] and not correct[: rank - 1].any()
    assert cells[("II", "allegro", "contact energy", "contact")]["objects"] == "1"

    # A second run finds everything up to date and writes the same tables.
    again, _ = evaluate_main(out=tmp_path / "again", command="contactgrasp eval test", **kwargs)
    assert again.read_text() == text
