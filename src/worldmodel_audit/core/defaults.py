"""Defaults and choices, defined once: the library's signatures, `wmaudit` and the pytest plugin all read these."""

from __future__ import annotations

import os
from pathlib import Path

# The audit: threshold from β of the validation positives, gates on the audited split.
BETA = 0.95
SPLIT = "test"
MAX_PFPR = 0.10
MIN_VALID_RET = 0.80
MAX_INVALID_SELECTION = 0.10
# A gate compares its point estimate with its bound (`point`), or the conservative end of its 95 % interval
# (`interval`: the upper end for an at-most bound, the lower end for an at-least bound). The unit bootstrap behind the
# pFPR, ValidRet and gap intervals: resamples and seed (deterministic).
GATE_ON = "point"
GATE_ON_CHOICES = ("point", "interval")
# An audit warns once when more than this share of its (positive, paired negative) pairs score exactly alike.
TIE_WARNING_SHARE = 0.5
BOOTSTRAP_RESAMPLES = 2000
BOOTSTRAP_SEED = 0

# Seconds one scoring call of a model may take before it is stopped (`--timeout`, `--audit-timeout`); None: no limit.
SCORING_TIMEOUT: float | None = None
MAX_SCORING_TIMEOUT = 7 * 24 * 3600.0  # a week: the largest limit taken (the interval timer overflows far beyond it)
# Batches scored a second time before a set's scores are cached, one drawn from each of this many stretches of the run
# (seeded by the cache key); a set of at most this many batches is scored twice whole.
REPEAT_CHECK_BATCHES = 8

# Where results live, relative to the working directory (the cache dir can be moved by WMAUDIT_CACHE_DIR).
CACHE_DIR = Path(".wmaudit/cache")
CACHE_ENV = "WMAUDIT_CACHE_DIR"
CORPUS_DIR = Path(".wmaudit/counterexamples")
# Every cache entry is sealed with an HMAC-SHA256 under a per-user key kept outside the cache (created on first use,
# 32 random bytes, mode 0600): $WMAUDIT_CACHE_KEY names its file, else it is KEY_FILE under $XDG_CONFIG_HOME
# (else ~/.config). An entry sealed under another key (a shared, forged or restored cache) reads as a miss.
KEY_ENV = "WMAUDIT_CACHE_KEY"
KEY_FILE = Path("worldmodel-audit/cache-key")
KEY_BYTES = 32

# Seeds (environment resets, planners, training, Hypothesis): what numpy's seeding takes, 32 bits.
MAX_SEED = 2**32 - 1

# Building sets.
TASKS = ("PickCube-v1", "StackCube-v1", "PushCube-v1")
BASES_PER_TASK = 50
SIM_BACKENDS = ("auto", "cpu", "gpu")
SIM_BACKEND = "cpu"  # the shipped set's physics
EXECUTORS = ("local", "ray")
GPU_ENVS = 128  # parallel envs per GPU simulator: one replay batch

# Portable verification (measured on the shipped set, replayed on an AMD EPYC, AVX2, against the build machine's
# recording): reset(seed) landed 1 ulp (6e-8) off the recorded start on 6 of 150 bases; with the recorded start
# reached, all 1109 labels agreed, 543 trajectories were bitwise equal and 1073 within TRAJECTORY_ATOL.
START_ATOL = 1e-5  # max |reset(seed) − recorded start| a replay accepts (and restores to the recorded values)
TRAJECTORY_ATOL = 1e-2  # max |Δ| of a replayed trajectory's non-velocity observations that counts as "the same"
FRAGILITY_DRAWS = 3  # replays of each admitted branch from a perturbed start; a label that flips is B_fragile
FRAGILITY_ULPS = 4  # how far each perturbation moves a start's positions, orientations and joint positions
# Start images re-rendered on another machine: bitwise equal on the one measured (lavapipe, AMD EPYC vs. the build
# machine); elsewhere at most IMAGE_FRACTION of the pixels may differ, by more than IMAGE_LEVELS (uint8 / mm).
IMAGE_LEVELS = 8
IMAGE_FRACTION = 1e-3

# The largest dataset a set's HDF5 file may declare (a trajectory or a start's images is kilobytes): a file declaring
# more is corrupted or crafted, and reading it would exhaust memory.
MAX_ARRAY_BYTES = 1 << 30

# Control modes: sets are built in the tasks' own mode (end-effector position deltas) and can be converted to
# these (`wmaudit convert`), every converted branch replayed in its new mode.
SOURCE_CONTROL_MODE = "pd_ee_delta_pos"
CONVERSION_MODES = ("pd_joint_pos", "pd_joint_delta_pos", "pd_ee_delta_pose")

# Camera observations of each base's start state (beside the state data, outside the content hash): ManiSkill's
# obs modes and what each stores; a model that declares `observes` gets those images in its Batch.
OBS_MODES = ("rgb", "rgbd")
OBS_KINDS = {"rgb": ("rgb",), "rgbd": ("rgb", "depth")}

# The widest panel `wmaudit render --width` draws (each frame is rendered at that width: memory grows with its square).
MAX_RENDER_WIDTH = 4096

# Searching λ: simulator calls per (task, operator) case; shrinking may use as many again.
SEARCH_BUDGET = 30
SEARCH_MODES = ("planner", "threshold")
SEARCH_MODE = "planner"

# Attacking the model with planners: the exploit-rate gate, the start, each planner's model-evaluation budget per
# unit (CEM's 6 x 128 plus the start plan), and simulator replays per shrink of an exploit.
MAX_EXPLOIT_RATE = 0.10
MAX_CLOSED_LOOP_FAILURE = 0.10  # `wmaudit attack --loop closed`: share of starts where MPC with the model fails
PLANNER = "cem"
START = "warm"
STARTS = ("warm", "noise", "cold")
ATTACK_BUDGET = 6 * 128 + 1
PLAN_SHRINK_BUDGET = 24
# Closed-loop MPC (`--loop closed`): replan every K executed steps, each replanning with the attack's budget
# (CEM's 6 x 128 plus the warm start: the shifted previous plan).
LOOPS = ("open", "closed")
LOOP = "open"
REPLAN_EVERY = 5
REPLAN_BUDGET = ATTACK_BUDGET
# The oracle planner: the same planner with the simulator as the scorer (the final step's normalized dense reward,
# 1 exactly where the task succeeds), open loop from the cold start, CEM 4 x 64 plus the start plan.
ORACLE_ITERATIONS = 4
ORACLE_SAMPLES = 64
ORACLE_BUDGET = ORACLE_ITERATIONS * ORACLE_SAMPLES + 1
MAX_PLANNING_GAP: float | None = None  # the pytest gate `--audit-max-planning-gap` (off by default)

# Reference models and their training regimes (names only: the code lives in `models`, which imports torch).
MODELS = ("gru", "rssm-lite")
REGIMES = ("success-only", "random-fail", "action-interv", "pairwise-rank")
# Beyond the paper: closed-loop hard-negative mining against the attack planners (not part of the reproduction).
ADVERSARIAL_REGIME = "planner-adversarial"
# The planner-conservative regime: pairwise-rank's terms for the model's steps, then planners run against the current
# model and a margin keeps q(a⁺) above their picks, checked every CONSERVATIVE_CHECK_EVERY steps by the attack's
# planners on the train starts, each pick that beats a⁺ replayed, until no (planner, start)'s pick beats a⁺ and fails
# on more than CONSERVATIVE_TARGET of them, or CONSERVATIVE_MAX_STEPS (then: not converged).
CONSERVATIVE_REGIME = "planner-conservative"
TRAIN_REGIMES = (*REGIMES, ADVERSARIAL_REGIME, CONSERVATIVE_REGIME)
CONSERVATIVE_TARGET = 0.05
CONSERVATIVE_MARGIN = 1.0
CONSERVATIVE_CHECK_EVERY = 200
CONSERVATIVE_REFRESH_EVERY = 10
CONSERVATIVE_MAX_STEPS = 3000
# The check's cost: the attack's planners at its budget on every train start took ≈ 150 s a check for 105 starts on
# one loaded core (measured 2026-12-21), so a check plans from a fixed random sample of the train starts.
CONSERVATIVE_CHECK_STARTS = 21
# The regime's plan prior (`models/plan_prior`): a GP per task over the train a⁺, its nugget (relative to the
# kernel's unit amplitude), the ball's radius (the χ²_D mean plus this many of its standard deviations, in units of
# the calibrated variance), and the lengthscales (per √(feature dims)) its leave-one-out fit chooses from.
PLAN_PRIOR_NOISE = 1e-4
PLAN_PRIOR_QUANTILE = 3.0
PLAN_PRIOR_LENGTHSCALES = (0.25, 0.5, 1.0, 2.0)
# The share of held-out train a⁺ each task's ball must hold (split-conformal on the leave-one-out predictions): the
# audit's threshold keeps 95 % of the val a⁺, so a ball that left out more would drag it to 0.
PLAN_PRIOR_COVERAGE = 0.98
MINING_ROUNDS = 2
MINING_PLANNERS = ("cem",)
MINING_STARTS = ("warm", "cold")
# The data engine (`wmaudit mine`): fresh seeds far above the shipped set's, each planner from each start, and the
# simulator's label on the pick and the next-best distinct candidates of every run.
MINE_FIRST_SEED = 100_000
MINE_BASES_PER_TASK = 10
MINE_LABELS = 8
MINE_PLANNERS = ("cem",)
MINE_STARTS = ("warm", "cold")
# Training starts at scale (`wmaudit starts`): the expert's a⁺ from fresh seeds above the mined ones, admitted by one
# replay (and the hold-still check), no perturbed-start draws and no planner labels: what the plan prior and the
# conservative term need, at about 1 s a start on one core.
STARTS_FIRST_SEED = 1_000_000
STARTS_PER_TASK = 100
STARTS_FRAGILITY_DRAWS = 0
MODEL = "rssm-lite"
REGIME = "pairwise-rank"
REPRODUCE_SEEDS = 5
REPRODUCE_QUICK_STEPS = 25  # training steps per run of `wmaudit reproduce --quick` (a pipeline check)


def beta_label(beta: float) -> str:
    """β as a percentage for metric names: 0.95 -> "95", 0.975 -> "97.5"."""
    return f"{beta * 100:.10g}"


def key_path() -> Path:
    """The cache key's file: $WMAUDIT_CACHE_KEY, else KEY_FILE under $XDG_CONFIG_HOME (else ~/.config)."""
    if os.environ.get(KEY_ENV):
        return Path(os.environ[KEY_ENV])
    config = os.environ.get("XDG_CONFIG_HOME") or Path.home() / ".config"
    return Path(config) / KEY_FILE


def cache_dir() -> Path:
    """Where derived data is cached (scores, verification stamps): $WMAUDIT_CACHE_DIR, else CACHE_DIR."""
    return Path(os.environ.get(CACHE_ENV) or CACHE_DIR)
