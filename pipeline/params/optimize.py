"""Parameters of the `optimize` stage (paper Eq. 2-5, authors' implementation defaults).

"Authors' code" is the ContactGrasp release of DART (github.com/contactgrasp/dart,
``src/grasp_analyzer.cpp`` and ``src/optimization/contact_prior.cpp``).
"""

from __future__ import annotations

from dataclasses import dataclass

from pipeline.errors import InputError, UnknownNameError

RESTART_CHOICES = ("residual", "labels", "band")
"""The values of ``OptimizeParams.restart_choice``."""


@dataclass(frozen=True)
class OptimizeParams:
    lambda_a: float = 150.0
    """Weight of attractive contact points (paper; authors' code: 150)."""
    lambda_r: float = 20.0
    """Weight of repulsive contact points (paper; authors' code: 20)."""
    lambda_t: float = 25.0
    """Weight of the thumb-contact term (paper; authors' code: 25)."""
    lambda_i: float = 100.0
    """Weight of hand-object intersection, per hand surface sample (authors' code: 100)."""
    lambda_self: float = 5.0
    """Weight of hand self-intersection, per hand surface sample (authors' code: 5)."""
    normalize_by_attractive: bool = True
    """Divide lambda_a and lambda_r by the number of attractive points used, as the
    authors' code does, so that L_grasp does not grow with the contact map's size."""
    attract_distance_m: float = 0.02
    """An attractive point farther than this from every hand part is inactive (authors'
    code: 2 cm). A hand card may override it (``[optimize] attract_distance_m``; the
    Allegro card sets the authors' 5 cm)."""
    attract_tolerance_m: float = 0.0
    """An attractive point whose nearest part is within [0, this] of it counts as touched
    (zero residual; beyond it the residual is SDF - this), metres. 0 is the paper's
    lambda_a SDF^2. A map that defines contact as "within d of the hand" (the demo
    source, ``ContactParams.demo_distance_m`` = 5 mm) has its optimum at the demo only
    with a tolerance near d (benchmarks/bench_optimize_recovery.py)."""
    repulse_distance_m: float = 0.02
    """A repulsive point farther than this from its nearest part is inactive, and the
    repulsive residual is ``repulse_distance_m - SDF`` (authors' code: 2 cm)."""
    repulse_line_radius_m: float = 0.01
    """Repulsion acts only when the nearest part's closest point lies within this distance
    of the line through the contact point along its surface normal (authors' code: 1 cm)."""
    tau_n: float = 0.5
    """Cylindrical activation of repulsion: |unit grad SDF_k(p) . n| > tau_n (paper's
    activation; its value is not printed there, cos 60 deg is this project's choice)."""
    gate_band_cos: float = 0.1
    """Width in |g . n| over which the repulsive gate ramps from 0 (at tau_n) to 1, so that
    L stays continuous where a point activates (this project's choice)."""
    max_attractive_points: int = 500
    """At most this many attractive points, subsampled deterministically (authors' code: 500)."""
    max_repulsive_points: int = 2000
    """At most this many repulsive points, subsampled deterministically (authors' code: 2000)."""
    hand_samples_per_cm2: float = 0.5
    """Surface samples on the hand's collision geoms for the intersection terms, per cm^2
    of geom surface (at least 4 per geom). This project's choice: about one per 1.4 cm x
    1.4 cm patch; the guard points (``guard_spacing_m``) on the object inside hand parts
    and the box edges' samples (``hand_edge_spacing_m``) cover what falls between them."""
    capsule_axis_spacing_m: float = 0.003
    """Points along the axis of every capsule (and the centre of every sphere) of the hand
    at most this far apart, metres, ends included (0: none). A capsule is its axis swept by
    a ball of radius r, so it sinks into the object by r - SDF(axis point) where that is
    positive: exact at a point of the axis nearest to a flat patch of the object, and the
    axis points' own Jacobian gives the rows. The surface samples, 1.4 cm apart, missed
    fingertips sinking in between them by up to 1.6 mm (human20's distal capsules on the
    mug: the optimizer's depth 1.3 mm, the dense measure's 2.9). This project's choice."""
    hand_edge_spacing_m: float = 0.002
    """The edges of the hand's box geoms and the rims of its cylinders also get samples at
    most this far apart, metres (0: only the face grids' own). An edge pressed into the
    object sinks deepest, and the object's surface beside it lies only part of that depth
    inside the box, so the guard points below cannot see it. Where an edge crosses a rim
    the depth peaks between two samples and falls off linearly on both sides, so the
    samples miss up to half their spacing of it. This project's choice, measured on the
    mug's full Allegro D (2152 grasps per intent, handoff / use, benchmarks/bench_optimize.py
    with a 1 mm recheck): at 4 mm, 13 / 5 grasps sank deeper than 2 mm (up to 2.27 mm); at
    2 mm none (at most 1.98 mm), for 1.14x / 1.19x the time."""
    guard_spacing_m: float = 0.004
    """Spacing of the object-surface points that guard hand-object penetration
    (``contact.surface_guard_points``), metres; 0 leaves the guard to the contact-map
    points in use. The hand samples and the contact-map points alone let parts sink up to
    ~7 mm into the object between them (a thin wall through a finger, a rim into a palm
    box): ``optimize.dense_penetration_mm`` found 65-75 % of the mug's Allegro grasps deeper
    than 2 mm. Every guard point inside a part adds to the intersection term (weight
    ``lambda_i``), gets a non-penetration row within ``guard_margin_m`` and counts in the
    penetration depth. This project's choice, measured in benchmarks/bench_optimize.py (3 mm
    cost ~15 % more time for no fewer deep grasps, 5 mm let 2.5 % through)."""
    guard_margin_m: float = 0.005
    """Guard points within this distance of a hand part get a non-penetration row in the
    QP, metres. Those farther out are not tracked until a part comes this near (a step
    that pushes one past the depth bound is refused like any other): at 15 mm, the hand
    samples' margin, the guard took ~1.45x the time for the same grasps."""
    guard_sharp_angle_deg: float = 20.0
    """Object edges whose faces meet at more than this angle get guard points along them
    (every ``guard_edge_spacing_m``), degrees: where a rim or a corner presses into a part."""
    guard_edge_spacing_m: float = 0.002
    """Largest gap between the guard points along a sharp edge, metres. Where an edge of
    the object crosses the inside of a part (the knife's blade through a palm box), its
    depth in the part peaks between two edge points and falls off on both sides, as a box
    edge's does in the object (``hand_edge_spacing_m``). This project's choice, measured
    on every bundled object's D (every 8th grasp, benchmarks/bench_optimize_sweep.py): at
    4 mm, a long edge of the knife's blade sank 2.30 mm into Allegro's palm between two edge
    points that saw 1.02 mm."""
    guard_crease_radius_m: float = 0.004
    """Edges below ``guard_sharp_angle_deg`` also get guard points along them where the
    surface bends across them more tightly than this radius, metres (0: the angle alone):
    a rounded corner cut into facets that each turn less than the angle presses into a part
    like a sharp one, and the surface's own guard points, up to ~4 mm from its apex, sit
    lower on the bend. This project's choice, measured like ``guard_edge_spacing_m``: the
    cell phone's rounded corner (facets of 11-19 deg, 1.5 mm wide) sank 2.23 mm into
    Menagerie Allegro's finger while its guard points saw 1.85 mm; with a 4 mm radius they
    see all of it."""
    penetration_limit: bool = True
    """Also bound hand-object penetration as hard QP inequalities (tasks.PenetrationLimit);
    the lambda_i penalty alone lets attraction pull parts a few mm into the object."""
    penetration_allowance_m: float = 0.001
    """Penetration the hard limit allows per linearized step, metres (half the 2 mm
    acceptance bound, leaving room for the linearization error)."""
    penetration_margin_m: float = 0.015
    """Hand samples (and, without guard points, contact points) closer than this to the
    other surface get a non-penetration row in the QP, metres."""
    candidate_margin_m: float = 0.0
    """Contact-point / hand-part candidate pairs are recomputed once a part has moved this
    far since the last time (an exact speed-up: see ContactTask.nearest), metres; 0: each
    point's nearest part is found afresh at every configuration. This project's choice,
    measured on bench_optimize's D (mug x Allegro, 122 grasps, the same results bitwise):
    a descent's step moves some part farther than 1 cm nearly every time, so at 1 cm the
    pairs were recomputed at every step anyway, with 2-3 times the pairs to keep and
    evaluate; 0 ran 1.12x (handoff) and 1.15x (use) as fast with the compiled kernels
    (optimize.md's A/B at acb0f02), and 0.93x without them, where the per-call refresh
    measures every part at every point."""
    max_penetration_m: float = 0.002
    """A step that leaves the hand deeper in the object than this, and deeper than before
    the step, is refused like one that raises L (the stage's 2 mm acceptance bound)."""
    certify_penetration: bool = True
    """Prove every result of the stage within ``max_penetration_m``, not only on its samples
    (:class:`pipeline.optimize.PenetrationCertificate`, the sample stage's final check: the
    signed distance is 1-Lipschitz, so cells of the hand's surfaces and covers of the
    object's, refined where needed, bound the depth between the samples too). A descent
    whose result the check cannot prove is run again from its start with every step proven
    before it is accepted. The optimizer's samples alone let an edge of the hand crossing an
    edge of the object sink up to 2.19 mm (benchmarks/bench_optimize_sweep.py at 699fa3d,
    6 of 17942 grasps). This project's choice; the check errs on the safe side by up to its
    finest cells, so a few grasps stop a little shallower than the samples would let them."""
    certificate_object_spacing_m: float = 0.0004
    """Finest spacing of the certificate's object-surface covers, metres, below the sample
    stage's own (``SampleParams.object_refine_spacings_m``, whose finest cover of radius
    ~0.56 mm fails any object point deeper than ~1.4 mm in a hand part): a cover of radius
    ~0.28 mm fails those deeper than ~1.7 mm. It is measured only around the points the
    coarser covers leave unsettled, and costs ~1 s and ~50 MB per worker on a 560 cm^2
    object (the wine glass). This project's choice."""
    drive_out_penetrating_start: bool = True
    """A start deeper than ``max_penetration_m`` is first driven out of the object: a
    phase of up to ``max_iterations`` QP solves on L plus the object surface inside hand
    parts (``tasks.SurfaceInsideTask``, weight lambda_i), with the penalties as the only
    guard (no PenetrationLimit rows, no "no deeper than before" rule, which together
    freeze such a start), then the normal optimization from there. Starts within the bound
    (every grasp of the sample stage) are unaffected. This project's choice, measured in
    benchmarks/bench_optimize_recovery.py."""
    step_translation_m: float = 0.005
    """Trust region: largest palm translation per step, metres (keeps every point's
    motion per step within penetration_margin_m, where the limit rows are valid)."""
    step_rotation_rad: float = 0.04
    """Trust region: largest change of each palm rotation component per step, radians."""
    step_joint_rad: float = 0.08
    """Trust region: largest change of each joint per step, radians."""
    max_iterations: int = 40
    """Iteration limit (authors' code: 40)."""
    lm_damping: float = 25.0
    """Initial Levenberg-Marquardt damping added to the diagonal of J^T J (authors' code:
    25). It adapts per grasp: divided by ``lm_decrease`` after a step that lowers L,
    multiplied by ``lm_increase`` (and the step retried) after one that does not."""
    lm_increase: float = 4.0
    """Damping factor after a rejected step (classic LM schedule)."""
    lm_decrease: float = 3.0
    """Damping divisor after an accepted step (classic LM schedule)."""
    lm_min_damping: float = 1e-6
    """Lower bound of the adaptive damping (keeps the QP strictly convex)."""
    max_rejections: int = 6
    """Consecutive rejected steps after which a grasp counts as converged."""
    relative_tolerance: float = 1e-2
    """Stop when an accepted step lowers the objective by less than this fraction of the
    part of it that a step can lower (L less the constant of the attractive points parked
    beyond the attraction distance, ``GraspOptimizer.parked_cost``). This
    project's choice, measured on the bench's D (benchmarks/bench_optimize.py): with the
    no-deeper penetration rows steps are rarely refused, and 1e-3 spent ~40 % more
    iterations on a creeping tail (mean L 0.018 vs 0.027 at 1e-2; before those rows,
    1e-3 ended at 0.043)."""
    absolute_tolerance: float = 1e-9
    """Stop once L is below this (L's units: weight x m^2; with lambda_a / N_a ~ 3, one
    attractive point 0.6 mm off gives ~1e-6; maps from specs end near 1e-2, so only
    demo maps with a tolerance band get here). With a band, L nearly vanishes on poses
    around the demonstration, and at 1e-6 the loop stopped on their edge, a few points
    still 0.5 mm outside the band: on the recovery benchmark's 50 issue-size trials per
    hand (8192-point maps) 1e-9 recovered 36 / 56 / 24 % (allegro / barrett / human20)
    against 34 / 54 / 16 % at 1e-6, for ~25 % more iterations."""
    restarts: int = 0
    """Besides the given start, optimize from this many palm poses drawn around it (the
    joints as given; ``restart_translation_m``, ``restart_rotation_deg``) and return the
    result of least L within ``max_penetration_m``: a multi-start search where L has
    local minima a start's error apart, as a demo map's does for a start 2 cm and 20 deg
    off (benchmarks/bench_optimize_recovery.py). Each restart costs one more
    optimization, so D is refined with 0, the paper's single descent. The draws are
    seeded by the start's own qpos: a grasp's result does not depend on the process or
    the order it runs in."""
    restart_choice: str = "residual"
    """Which of the starts' results ``restarts`` keeps, among those within
    ``max_penetration_m`` (all if none is): ``"residual"``, the one of least L; or the one
    whose contact reproduces the map best as a demonstration (a hand part within
    ``label_contact_distance_m`` of every attractive point and of no repulsive one;
    ``GraspOptimizer.map_fit``), ties by least L: ``"labels"``, fewest points whose
    label differs, or ``"band"``, least sum of squared distances by which points lie on
    the wrong side of that distance. L keeps repulsive points only where a part lies
    directly above them (``tau_n``), the map's labels count every one a part comes near.
    On the recovery benchmark's bundled objects with 48 restarts (50 trials per hand,
    barrett / allegro / human20) least L recovered 42 / 34 / 28, the labels 44 / 36 / 26
    and the band 45 / 37 / 26 (c7d8586; the band was proposed from an earlier run of it);
    on the mug's own 50 trials per hand 47 / 33 / 28, 45 / 32 / 31 and 47 / 32 / 27."""
    label_contact_distance_m: float = 0.005
    """A contact point counts as touched by the grasp when a hand part lies within this
    distance of it (``restart_choice = "labels"`` or ``"band"``); the demo source's own
    definition (``ContactParams.demo_distance_m``), metres."""
    restart_translation_m: float = 0.02
    """A restart's palm shift, uniform in [0, this] along a uniformly random direction,
    metres (the recovery protocol's start error)."""
    restart_rotation_deg: float = 20.0
    """A restart's palm turn about its origin, uniform in [0, this] about a uniformly random
    axis, degrees (the recovery protocol's start error)."""
    grid_sdf_in_iterations: bool = False
    """Object SDF from its trilinear grid alone inside the iterations (no exact mesh
    queries near the surface, p99 error < 0.5 mm); the returned grasp's residual and
    penetration are evaluated exactly. Off by default: measured on the mug with Allegro
    (benchmarks/bench_optimize.py) it gained ~12 % in speed but raised the median L and
    let the exact final depth exceed 2 mm on some grasps."""
    grid_penetration_margin_m: float = 0.0005
    """With the grid SDF in the iterations, steps are refused from ``max_penetration_m``
    minus this (the grid's p99 error near the surface), so the exact final depth keeps
    the bound, metres."""
    solver: str = "daqp"
    """QP solver of the LM step: daqp, called directly on the QP that ``mink.solve_ik``
    builds, or any other backend qpsolvers finds installed, through ``mink.solve_ik``
    (``pip install -e ".[qp]"`` installs those measured in benchmarks/bench_qp_solvers.py:
    daqp was the fastest, quadprog the only other within 2x of it)."""
    coupling_cost: float = 1.0
    """Cost of mink's EqualityConstraintTask, which holds the couplings as hard QP
    equalities where the optimizer does not step in the independent DOFs (a ``solver``
    other than daqp, or a model whose equalities are not all linear joint couplings); the
    cost only scales the feedback that removes drift."""

    def __post_init__(self) -> None:
        if self.solver != "daqp":
            import qpsolvers  # checks every backend it knows: only where another one is asked for

            if self.solver not in qpsolvers.available_solvers:
                raise UnknownNameError("QP solver", self.solver, qpsolvers.available_solvers,
                                       where="[optimize] solver")
        if self.restart_choice not in RESTART_CHOICES:
            raise UnknownNameError("restart choice", self.restart_choice, RESTART_CHOICES,
                                   where="[optimize] restart_choice")
        if self.guard_spacing_m > 0.0 and not self.guard_edge_spacing_m > 0.0:
            raise InputError(f"[optimize] guard_edge_spacing_m must be a positive distance in metres while "
                             f"guard_spacing_m > 0, got {self.guard_edge_spacing_m!r}: e.g. 0.002, or "
                             f"guard_spacing_m = 0 to switch the guard points off")
