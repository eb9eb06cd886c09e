"""Parameters of the `sample` stage (GraspIt!-style simulated annealing).

Sources of the defaults:

- Seeds (a, theta, d) and "best 2 per run": the ContactGrasp paper (Brahmbhatt et al. 2019).
- Contact energy: GraspIt!'s ``ContactEnergy::energy`` (graspit-simulator/graspit,
  ``src/EGPlanner/energy/contactEnergy.cpp``): per virtual contact ``|distance|`` in millimetres
  plus ``(1 - cos(normal misalignment)) * 100 / 2``, averaged over the contacts.
- Annealing schedule: GraspIt!'s ``SimAnn`` with ``ANNEAL_DEFAULT`` (``simAnn.cpp``,
  ``simAnnParams.cpp``): Ingber cooling ``T = T0 exp(-c k^(1/d))`` with T0 = 1e6, c = 7, d = 8
  for both the neighbour and the acceptance temperature, the step counter starting at
  K0 = 30000, energies scaled by ERR_ADJ = 1e-6 in the acceptance test, neighbour scale
  NBR_ADJ = 1.
- Search variables and their ranges/maximum jumps: GraspIt!'s ``PositionStateApproach`` and
  ``PostureStateEigen`` (``searchStateImpl.cpp``): approach distance -30..200 mm (jump 100 mm),
  two wrist angles within +-60 deg (jump 30 deg), eigengrasp amplitudes with jump = range / 4.
- Unique-solution threshold 0.2: GraspIt!'s ``SimAnnPlanner`` best list
  (``addToListOfUniqueSolutions(..., 0.2)``), here in our normalized state metric.

The paper's GraspIt! run used 45,000 annealing steps per seed. We run ``n_steps`` steps and map
step ``i`` onto GraspIt!'s counter ``k = K0 + i * graspit_steps / n_steps``, so that the
temperatures sweep the same range as GraspIt!'s full schedule in fewer, batched steps.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class SampleParams:
    n_approach_points: int = 64
    """Approach points seeded in any case, sampled uniformly on the surface; seeds = points x
    rolls x distances. 64 x 4 x 4 seeds, 2 grasps each, are 2048 candidates: never more than
    ``min_grasps`` needs, so the default never seeds more than the target asks for."""
    min_grasps: int = 2048
    """Target size of D (issue: |D| >= 2048): after the first ``n_approach_points``, further
    chunks of ``chunk_points`` approach points are seeded while D holds fewer. D is the
    shortest run of chunks, from the first, that reaches the target (at least the first
    ``n_approach_points``), so it ends less than one chunk's grasps above it."""
    chunk_points: int = 16
    """Approach points per chunk. Each chunk is annealed, auto-closed and checked with its own
    random stream (``np.random.SeedSequence(seed, spawn_key=(chunk,))``), by whichever of the
    stage's processes is free, so chunks keep every worker busy with no wait between them, and
    D does not depend on the number of workers. Smaller chunks overshoot ``min_grasps`` less
    but batch fewer chains: wine glass x human20, 1 process, CPU seconds per approach point
    0.146 / 0.111 / 0.096 / 0.090 for chunks of 4 / 8 / 16 / 32 points."""
    max_approach_points: int = 1024
    """Upper bound on the approach points seeded: an object and hand whose yield stays too low
    ends here with a smaller D (and a warning)."""
    roll_angles_deg: tuple[float, ...] = (0.0, 90.0, 180.0, 270.0)
    """Roll about the approach vector (paper)."""
    approach_distances_m: tuple[float, ...] = (0.0, 0.01, 0.02, 0.03)
    """Palm distance from the surface (paper: 0, 1, 2, 3 cm)."""
    keep_per_seed: int = 2
    """Best grasps of each annealing run that join D (paper: top 2)."""
    spare_per_seed: int = 2
    """Further unique states each annealing run lists (GraspIt!'s planner keeps a list of best
    unique solutions): when one of a run's best ``keep_per_seed`` fails the checks, its
    next-best states are tried, best first; a run still gives at most ``keep_per_seed``
    grasps."""
    max_penetration_m: float = 0.002
    """Grasps whose hand penetrates the object deeper than this are rejected (issue: 2 mm)."""
    search_penetration_m: float = 0.0
    """Depth to which the sampled hand points may enter the object during annealing and
    auto-close (GraspIt!: colliding states are illegal). The slack up to ``max_penetration_m``
    absorbs the object bulging between neighbouring hand points."""
    far_distance_m: float = 0.04
    """Contacts farther than this from the object's bounding box are measured to an
    approximate nearest surface point (see ``GraspSampler._far_query``), metres."""

    # --- annealing budget and GraspIt!'s schedule (simAnn.cpp, ANNEAL_DEFAULT) ---
    n_steps: int = 60
    """Annealing steps per chain (all chains advance together); GraspIt!'s counter is mapped
    onto them so the whole temperature range of ``graspit_steps`` steps is swept."""
    graspit_steps: int = 45_000
    """Annealing steps GraspIt! ran per seed in the paper."""
    graspit_start_step: int = 30_000
    """GraspIt!'s DEF_K0: the step counter starts here (ANNEAL_DEFAULT)."""
    t0: float = 1.0e6
    """GraspIt!'s DEF_T0, initial temperature."""
    neighbor_cooling: float = 7.0
    """GraspIt!'s YC: cooling constant of the neighbour temperature."""
    neighbor_dims: int = 8
    """GraspIt!'s YDIMS: dimension exponent of the neighbour cooling."""
    accept_cooling: float = 7.0
    """GraspIt!'s HC: cooling constant of the acceptance temperature."""
    accept_dims: int = 8
    """GraspIt!'s HDIMS: dimension exponent of the acceptance cooling."""
    neighbor_scale: float = 1.0
    """GraspIt!'s NBR_ADJ: neighbour temperature multiplier."""
    energy_scale: float = 1.0e-6
    """GraspIt!'s ERR_ADJ: energies are multiplied by this in the acceptance probability."""

    # --- contact energy (contactEnergy.cpp) ---
    distance_weight_per_m: float = 1000.0
    """GraspIt! measures the contact distance in millimetres: 1000 energy units per metre."""
    normal_weight: float = 50.0
    """GraspIt!'s misalignment weight: (1 - cos) * 100 / 2."""

    # --- search variables (searchStateImpl.cpp: PositionStateApproach, PostureStateEigen) ---
    approach_offset_range_m: tuple[float, float] = (-0.03, 0.2)
    """Palm displacement along the approach vector from the seed (towards the object > 0);
    GraspIt!'s 'dist' variable: -30..200 mm."""
    approach_offset_jump_m: float = 0.1
    """Largest single move of the approach offset (GraspIt!: 100 mm)."""
    wrist_range_rad: float = 1.0471975511965976
    """Half-angle of the cone explored around the approach vector (GraspIt!: pi/3 per wrist angle)."""
    wrist_jump_rad: float = 0.5235987755982988
    """Largest single move of a wrist angle (GraspIt!: pi/6)."""
    eigengrasp_jump_fraction: float = 0.25
    """Largest single move of an eigengrasp amplitude as a fraction of its range (GraspIt!: 1/4)."""
    unique_state_distance: float = 0.2
    """States closer than this count as the same solution for the best list (GraspIt!: 0.2);
    metric: the largest change of any search variable divided by its maximum jump."""

    # --- auto-close (GraspIt!'s autoGrasp) ---
    close_step_rad: float = 0.1
    """Initial closing increment of each closing DOF per iteration, radians (metres for slides)."""
    close_min_step_rad: float = 0.005
    """The closing increment is halved after each overshoot until it falls below this."""
    contact_distance_m: float = 0.002
    """A link within this distance of the object is in contact and stops its DOFs."""
    min_contact_parts: int = 3
    """Grasps with fewer hand links within ``contact_part_distance_m`` of the object after
    auto-close are not grasps (a finger or two touching) and are rejected."""
    contact_part_distance_m: float = 0.005
    """A link this close to the object counts as touching it (issue: parts within 5 mm). The
    final check measures hand points every ``dense_point_spacing_m``, which can only
    overestimate a link's distance."""
    penetration_backoffs: int = 2
    """A grasp whose finger link the final check cannot show within ``max_penetration_m``
    opens the closing DOFs nearest to that link by ``penetration_backoff_rad``, at most this
    many times (the final check's cells see thin walls between auto-close's points); still
    too deep: rejected. Few rescue a grasp: with 8, 95 % of the grasps re-checked were still
    too deep (wine glass x human20), and the re-checks took 36 % of the stage's time."""
    penetration_backoff_rad: float = 0.03
    """Opening step of one penetration back-off, radians (metres for slides)."""
    self_collision_retries: int = 4
    """A grasp whose links collide with each other moves the DOFs driving them half way towards
    the open hand, at most this many times; still colliding: rejected."""

    # --- hand surface points (penetration and contact checks) ---
    coarse_point_spacing_m: float = 0.02
    """Spacing of the hand surface points used in every annealing step (speed)."""
    close_point_spacing_m: float = 0.005
    """Spacing of the points on the closing links checked in every auto-close iteration: the
    final check's ``dense_point_spacing_m``, so that a link closing onto a thin wall (a wine
    glass, a knife's blade) stops where the final check will measure it. With 1 cm points,
    links passed through such walls between their points; on the bundled objects those grasps
    were 0.5-0.8 mm deep on average (0.1-0.3 mm now) and the back-offs could rescue few."""
    dense_point_spacing_m: float = 0.005
    """Side of the cells of the hand geoms' surfaces in the final penetration check, metres;
    their samples are the dense hand points (which also measure which links touch)."""
    point_patch_m: float = 0.02
    """Side of the cubes that split the dense and closing points of each geom into patches with
    their own bounding spheres, so checks measure only the patches near the object (speed;
    the answers are the same)."""
    dense_patch_m: float = 0.01
    """Patch side of the final check's dense points: smaller than ``point_patch_m`` (that check
    has no per-patch Python loop), so fewer points far from the object are measured (speed)."""
    object_point_spacing_m: float = 0.004
    """Spacing of the object surface points of the final penetration check (they catch object
    edges and corners poking into a hand geom between the hand's own points): corners of
    sub-triangles, or grids on skinny triangles, with a proven covering radius (at most
    spacing / sqrt(2))."""
    object_refine_spacings_m: tuple[float, ...] = (0.002, 0.0008)
    """Finer object points, measured only around the points the cover before could not settle
    (as the hand cells, with the hand geoms' exact signed distance); at the finest cover
    (radius ~0.6-0.7 mm) an object point deeper than ~1.3 mm in a hand geom rejects the grasp."""
    min_cell_radius_m: float = 0.00025
    """The final check proves the depth bound, not only on samples. The signed distance is
    1-Lipschitz, so a cell (of a hand geom's surface, or of the object's) whose points all lie
    within r of its sample p is at most r - d(p) deep; a cell that this leaves possibly too
    deep is split in two and measured again, down to cells of this radius: an unsettled
    cell there (a sample deeper than 1.75 mm) rejects the grasp."""
    self_collision_depth_m: float = 0.001
    """Hand geoms of different links overlapping deeper than this are a self-collision."""

    # --- diversity report ---
    coverage_radius_m: float = 0.05
    """A surface sample is covered when a palm centre of D lies within this radius (issue: 5 cm)."""
    coverage_samples: int = 2000
    """Surface samples used to measure coverage."""
