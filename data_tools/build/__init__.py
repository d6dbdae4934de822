"""Scene logs -> samples (``drivebet data build``).

For every scene: anchors every ``anchor_interval_s`` for every ego candidate that exists
at the anchor and has valid waypoints up to ``min_future_s`` (``anchors``); the observation from
``drivebet.observation.build_observation``; the command (keep / left / right) from the
ego's lane changes during the future horizon; the T-waypoint target (x, y, yaw) in the
ego frame with a validity mask; the future boxes of the ``max_gt_agents`` agents nearest
at the anchor (within ``gt_range``) at each waypoint time, for evaluation (``sample``). Those boxes are
stored as each scene's table of agent boxes (one block of rows per step of g frames, g = gcd of
the anchor and waypoint strides, one row per agent) plus per sample the rows its slots read and
the ego pose that takes them to the ego frame (``drivebet.samples``, format 2): a sample costs
~1.2 kB instead of ~9 kB, and ``load_samples`` gives the dense boxes.

Partial futures: with the default ``min_future_s`` = ``future_s`` only anchors with a full
future are kept; a smaller value keeps anchors with a shorter (masked) future.
Crashes: with ``exclude_crash`` the recorded ego of a crashed scene is not used as an ego
from its crash frame on, so no target contains a crash. Perturbed driving (recovery data,
``SceneMeta.perturbed``): an anchor whose future horizon holds a perturbed frame of its ego
is not used, so targets show only the ego's own driving; its history may hold one.

Scenes are split into train / val / test (never samples, ``split``): scenes are ranked by a hash of
(seed, scene id) and cut by the configured fractions; with three or more scenes every split
with a fraction > 0 gets at least one. ``--split NAME`` (fractions 1 for NAME, 0 for the
others) puts every scene into one split, e.g. a data set only evaluated on; with no train
samples the manifest's ``stats`` (``stats``) is null and training on the folder is refused. Vectorised: each
scene's table is gathered into dense (frames x agents) arrays once (``scene``) and every sample is built by
indexing them. Two passes over the scenes (``pipeline``): the first validates every table and counts anchors
(a bad file fails the build before anything is written), the second fills per-split arrays memory-mapped in a
scratch folder beside the output, so the build's memory does not grow with the dataset.

Modules: ``config`` (BuildConfig), ``scene`` (DenseScene, road geometries), ``split``, ``anchors``
(anchor choice, commands), ``sample`` (one scene's samples and GT table), ``stats`` (train statistics),
``pipeline`` (build_samples, the manifest), ``cli`` (the command).
"""
