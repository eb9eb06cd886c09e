"""What sets the length of a descent: the optimizer's steps, measured one by one.

``bench_optimize`` finds 21-28 QP solves per grasp on the mug's Allegro D (use / handoff),
which with the per-solve cost sets the stage's rate. This benchmark asks what holds each
step back. For every step that lowers L it records the decrease that the linear model at
the point (the tasks' stacked weighted residual e and Jacobian W: ``|e|^2 - |e + W dq|^2``)
gives four steps: the undamped Gauss-Newton step, the damped one without the QP's limits,
the QP's step with its limits at the least damping the loop allows, and the step taken
(damped, limited); then the decrease L actually makes, the share of the gap to where the
descent ends that it closes, whether some component of dq is at the trust region's box
(``tasks.StepLimit``), the angle to the previous step, and the share of the contact points
in reach whose nearest hand part changes. It does so for the stage's defaults, a trust
region twice as large, and without the hard non-penetration rows (``penetration_limit``),
on the D that ``bench_optimize`` samples, both intents, without the certificate (its
re-runs would mix two descents' steps). Each variant's rate is timed on a plain pass; the
recorded pass runs the same descents again.

Writes reports/benchmarks/optimize_steps.md (~1 min on 2 cores).
Run: ``.venv/bin/python -m benchmarks.bench_optimize_steps``
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.bench_optimize import APPROACH_POINTS, FULL_SIZE_INTENTS, HAND, OBJECT, cpu_seconds, small_d
from benchmarks.common import markdown_table, write_report

TRUST_SCALE = 2.0
"""The larger trust region's factor on all three of its bounds."""


@dataclasses.dataclass(frozen=True)
class StepRecord:
    """One step that lowered the frozen L."""

    descent: int
    """Which descent (``_levenberg_marquardt`` call) of the optimizer it belongs to."""
    before: float
    """Frozen L before the step."""
    parked: float
    """The parked attractive points' constant in it (``GraspOptimizer.parked_cost``)."""
    model: tuple[float, float, float, float]
    """The linear model's decrease for the step taken, the same damped step without the QP's
    limits, the undamped Gauss-Newton step, and the QP's step at the least damping."""
    actual: float
    """The decrease of the frozen L."""
    unit_step: np.ndarray
    """(nv,) the step in units of the trust region's box."""
    changed: float
    """Share of the contact points in reach before and after whose nearest part changed."""


def recording_optimizer() -> type:
    """A subclass of ``pipeline.optimize.GraspOptimizer`` that appends a :class:`StepRecord`
    to ``records`` for every step that lowers the frozen L, and otherwise optimizes alike."""
    from pipeline.optimize import GraspOptimizer
    from pipeline.tasks import StepLimit

    class Recording(GraspOptimizer):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            self.box = next(limit.bound for limit in self.limits if isinstance(limit, StepLimit))
            self.records: list[StepRecord] = []
            self.descents = 0
            self._pending: dict | None = None

        def _levenberg_marquardt(self, qpos, certify_steps=False):
            self.descents += 1
            return super()._levenberg_marquardt(qpos, certify_steps)

        def step(self, damping):
            velocity = super().step(damping)
            if velocity is not None:
                W, e, task_diagonal = self.stacked_residual()
                H = W.T @ W
                H.flat[:: len(H) + 1] += damping + task_diagonal
                unlimited = -np.linalg.solve(H, W.T @ e)  # the same damped model, no box or rows
                newton = np.linalg.lstsq(W, -e, rcond=None)[0]  # undamped Gauss-Newton
                # The same QP with the least damping the loop allows (no step when it finds none).
                undamped = super().step(self.params.lm_min_damping)
                undamped = np.zeros_like(velocity) if undamped is None else undamped
                model = tuple(float(e @ e - m @ m) for m in (e + W @ velocity, e + W @ unlimited, e + W @ newton,
                                                              e + W @ undamped))
                state = self.contact_task.state(self.configuration)
                self._pending = {"before": self.scores()[0], "parked": self.parked_cost(), "model": model,
                                 "unit_step": velocity / self.box, "index": state["index"].copy(),
                                 "column": state["column"].copy()}
            return velocity

        def scores(self):
            found = super().scores()
            pending, self._pending = self._pending, None
            if pending is not None and found[0] < pending["before"]:
                after = self.contact_task.state(self.configuration)
                _, mine, theirs = np.intersect1d(pending["index"], after["index"], assume_unique=True,
                                                 return_indices=True)
                changed = float(np.mean(pending["column"][mine] != after["column"][theirs])) if mine.size else 0.0
                self.records.append(StepRecord(self.descents, pending["before"], pending["parked"], pending["model"],
                                               pending["before"] - found[0], pending["unit_step"], changed))
            return found

    return Recording


def step_stats(records: list[StepRecord], results: list, cpu_s: float, iteration_limit: int) -> dict:
    """The medians and shares of one variant's recorded steps and its results."""
    descent = np.array([r.descent for r in records])
    before = np.array([r.before for r in records])
    reducible = before - np.array([r.parked for r in records])
    predicted, unlimited, newton, undamped = np.array([r.model for r in records]).T
    actual = np.array([r.actual for r in records])
    unit = np.array([r.unit_step for r in records])
    same_descent = descent[1:] == descent[:-1]
    # The gap to where each descent's accepted steps end; a descent's last step closes its
    # whole gap, so those steps are left out of the share.
    end = {d: (before[descent == d] - actual[descent == d]).min() for d in np.unique(descent)}
    gap = before - np.array([end[d] for d in descent])
    not_last = np.append(same_descent, False)
    cosine = (np.einsum("ij,ij->i", unit[1:], unit[:-1])
              / np.linalg.norm(unit[1:], axis=1) / np.linalg.norm(unit[:-1], axis=1))[same_descent]
    iterations = np.array([r.iterations for r in results])

    def median_share(decrease: np.ndarray) -> float:
        return float(np.median(decrease / reducible))

    return {"grasps": len(results), "solves": float(iterations.mean()),
            "at_limit": float(np.mean(iterations >= iteration_limit)), "rate": len(results) / cpu_s,
            "median_l": float(np.median([r.residual for r in results])), "steps": len(records),
            "predicted": median_share(predicted), "unlimited": median_share(unlimited),
            "newton": median_share(newton), "undamped": median_share(undamped), "actual": median_share(actual),
            "of_gap": float(np.median(actual[not_last] / gap[not_last])),
            "ratio": float(np.median(actual / predicted)),
            "at_box": float(np.mean(np.any(np.abs(unit) >= 0.999, axis=1))), "cosine": float(np.median(cosine)),
            "changed": float(np.median([r.changed for r in records]))}


def main() -> None:
    from pipeline.hands import load_hand
    from pipeline.optimize import GraspOptimizer, grasp_qpos
    from pipeline.params import OptimizeParams
    from pipeline.tasks import ContactPoints, HandGeometry
    from pipeline.threads import one_blas_thread

    hand = load_hand(HAND)
    params = OptimizeParams()
    variants = {
        "stage defaults": params,
        f"trust region x{TRUST_SCALE:g}": dataclasses.replace(
            params, step_translation_m=TRUST_SCALE * params.step_translation_m,
            step_rotation_rad=TRUST_SCALE * params.step_rotation_rad, step_joint_rad=TRUST_SCALE * params.step_joint_rad),
        "no non-penetration rows": dataclasses.replace(params, penetration_limit=False),
    }
    started = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        obj, D, _, contact_maps = small_d(tmp, hand)
        qpos = grasp_qpos(hand, D)
        stats: dict[tuple[str, str], dict] = {}
        with one_blas_thread():
            for intent in FULL_SIZE_INTENTS:
                contact_map = contact_maps[intent]
                for label, variant in variants.items():
                    geometry = HandGeometry.from_hand(hand, variant)
                    contact = ContactPoints.select(contact_map, variant, 0)
                    plain = GraspOptimizer(geometry, contact, obj.sdf, variant)
                    plain.optimize(qpos[0])  # compiled kernels and caches warm
                    start = cpu_seconds()
                    results = [plain.optimize(q) for q in qpos]
                    cpu_s = cpu_seconds() - start
                    recorder = recording_optimizer()(geometry, contact, obj.sdf, variant)
                    recorded = [recorder.optimize(q) for q in qpos]
                    if [r.residual for r in recorded] != [r.residual for r in results]:
                        raise RuntimeError(f"{label}, {intent}: the recording changed the descents")
                    stats[label, intent] = step_stats(recorder.records, results, cpu_s, variant.max_iterations)
    rows = [[label, intent, st["grasps"], st["solves"], f"{100 * st['at_limit']:.0f} %", st["rate"], st["median_l"],
             st["steps"], st["newton"], st["unlimited"], st["undamped"], st["predicted"], st["actual"], st["ratio"], st["of_gap"],
             f"{100 * st['at_box']:.0f} %", st["cosine"], f"{100 * st['changed']:.1f} %"]
            for (label, intent), st in stats.items()]
    stage, larger, free = variants

    def share(value: float) -> str:
        return f"{100 * value:.1f} %"

    reading = "\n".join(
        f"- {intent}: the undamped Gauss-Newton model would lower the reducible L by "
        f"{share(stats[stage, intent]['newton'])} a step (medians), the damped one without the limits by "
        f"{share(stats[stage, intent]['unlimited'])}, the QP with its limits at the least damping by "
        f"{share(stats[stage, intent]['undamped'])}, the step taken by {share(stats[stage, intent]['predicted'])}; "
        f"L fell by {share(stats[stage, intent]['actual'])} (actual / model {stats[stage, intent]['ratio']:.2f}), "
        f"closing {share(stats[stage, intent]['of_gap'])} of the gap to the descent's end. The limited, least-damped "
        f"share is {share(stats[larger, intent]['undamped'])} with the box twice as large "
        f"({stats[larger, intent]['solves']:.1f} QP solves a grasp against {stats[stage, intent]['solves']:.1f}) "
        f"and {share(stats[free, intent]['undamped'])} without the rows."
        for intent in FULL_SIZE_INTENTS)
    header = ["variant", "intent", "grasps", "mean QP solves", "descents at the iteration limit",
              "grasps per CPU-s", "median L", "steps that lowered L", "Gauss-Newton model decrease / reducible L",
              "damped, no limits: model decrease / reducible L",
              "least damping, with the limits: model decrease / reducible L", "step taken: model decrease / reducible L",
              "actual decrease / reducible L", "actual / model (step taken)", "actual / gap to the descent's end",
              "steps with dq at the box", "median cosine to the previous step", "median share of nearest parts changed"]
    body = f"""
Object `{OBJECT}`, hand `{HAND}`, every grasp ({len(qpos)}) of the D that `bench_optimize`
samples ({APPROACH_POINTS} approach points), one warm optimizer per row, one BLAS thread.
Total {time.perf_counter() - started:.0f} s.

Per step that lowers the frozen L (the objective each step's model linearizes), medians
over the steps. The *model decrease* of a step dq is ``|e|^2 - |e + W dq|^2``, with the
tasks' stacked weighted residual e and Jacobian W at the point, for four steps: the
undamped Gauss-Newton one (least squares, nothing else), the damped one without the QP's
limits, the QP's with its limits (joint range, the trust region's box, the non-penetration
rows) at the least damping the loop allows (`OptimizeParams.lm_min_damping`), and the step
taken (the loop's damping, the limits). Decreases are shares of the L a step can lower (L
less the constant of the attractive points parked beyond reach,
`GraspOptimizer.parked_cost`, as the stopping test counts it). *Gap to the descent's end*:
the step's actual decrease over L before it less the L where the descent's last accepted
step ends (each descent's last step left out: it closes the whole gap). *At the box*: some
component of dq lies on the trust region's bound (`tasks.StepLimit`:
{params.step_translation_m * 1e3:g} mm, {params.step_rotation_rad:g} rad and {params.step_joint_rad:g} rad
per step by default). *Cosine*: between the step and the previous one of the same descent,
both in units of the box. *Nearest parts changed*: among the contact points within reach of
the hand before and after the step, the share whose nearest part is another one after it.
The recorded descents end where the plain, timed ones do (same residuals, checked).

{markdown_table(header, rows)}

In this run:
{reading}

How to read it: an actual / model ratio near 1 says the linear model holds over the step,
so a step is small because of what bounds it, not because the model is wrong. The four
model decreases split what bounds it: from the Gauss-Newton step, the damping alone
(second) against the limits alone (third), and both (the step taken). The variants split
the limits: a box twice as large, and no non-penetration rows. Without the rows the
descent is not the stage's: steps that push the hand deeper than the 2 mm bound are
refused instead, the damping grows, and it ends at a several times higher L (table), so
that row says what the rows cost a step, not how fast the stage could be. A step that
closes a share s of the gap leaves (1 - s)^k of it after k steps: a descent converges
linearly, at a rate the limits set.
"""
    print(write_report("optimize_steps", "optimize: what sets the length of a descent", body))


if __name__ == "__main__":
    main()
