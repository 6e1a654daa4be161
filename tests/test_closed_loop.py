"""Closed-loop MPC (`planning.closed_loop`) and the oracle planner (`planning.oracle`): the receding-horizon loop on a
stand-in simulator (replans, warm-start shifting, budget accounting, the model's obs0), the per-set oracle cache,
the metrics, and one real ManiSkill episode replayed to the same success."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import make_rollout, requires_sim
from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.models.protocol import Batch, LoadedModel
from worldmodel_audit.planning.attack import AttackConfig
from worldmodel_audit.planning.closed_loop import (
    Episode,
    LoopConfig,
    check_closed_loop,
    closed_loop,
    disagreement,
    oracle_success,
    plan_episode,
    planning_gap,
    planning_gap_gate,
    summarize_episodes,
)
from worldmodel_audit.planning.oracle import oracle, oracle_config
from worldmodel_audit.planning.planners import CEM, Planner, PlannerResult


class StandIn:
    """A stand-in simulator: the observation is (t, sum of executed first action dims, episodes begun); success
    where the executed first action dims sum above zero."""

    def __init__(self) -> None:
        self.steps, self.success, self.reward = 0, False, 0.0
        self.begins: list[tuple[str, int]] = []
        self.chunks: list[int] = []
        self._t, self._sum = 0, 0.0

    def begin(self, env_id: str, seed: int) -> np.ndarray:
        self.begins.append((env_id, seed))
        self._t, self._sum, self.success, self.reward = 0, 0.0, False, 0.0
        return self._obs()

    def step(self, actions: np.ndarray) -> np.ndarray:
        self.chunks.append(len(actions))
        self._t += len(actions)
        self.steps += len(actions)
        self._sum += float(np.sum(actions[:, 0]))
        self.success = self._sum > 0
        self.reward = 1.0 if self.success else 1.0 / (1.0 + abs(self._sum))
        return self._obs()

    def _obs(self) -> np.ndarray:
        return np.array([self._t, self._sum, len(self.begins)], np.float32)


def stand_in_replay(aset: fmt.AuditSet):
    """Replays whose verdict is the stand-in's (success where the first action dims sum above zero)."""
    calls = []

    def replay(env_id: str, seed: int, actions: np.ndarray):
        calls.append(seed)
        unit = next(u for u in aset.units.values() if u.seed == seed)
        base = make_rollout(seed, bool(np.sum(actions[:, 0]) > 0), unit.positive.init_state_sha256,
                            horizon=len(actions))
        return dataclasses.replace(base, actions=np.asarray(actions, np.float32))

    replay.calls = calls
    return replay


class Recording:
    """A model preferring positive first action dims; it records each batch's obs0 and horizon."""

    def __init__(self) -> None:
        self.seen: list[tuple[np.ndarray, int, int]] = []

    def score(self, batch: Batch) -> np.ndarray:
        self.seen.append((batch.obs0[0].copy(), batch.actions.shape[1], len(batch)))
        return 1 / (1 + np.exp(-batch.actions[:, :, 0].sum(1)))


class Shifting(Planner):
    """A planner that records its initial plans and picks initial + 0.01 (one model evaluation)."""

    name = "shifting"

    def __init__(self) -> None:
        self.initials: list[np.ndarray] = []
        self.picks: list[np.ndarray] = []

    def plan(self, score, initial, budget, rng, gradient=None, bounds=None, keep=0) -> PlannerResult:
        self.initials.append(initial.copy())
        pick = (initial + 0.01).astype(np.float32)
        self.picks.append(pick)
        return PlannerResult(pick, float(score(pick[None])[0]), 1, 1)


def _model(inner) -> LoadedModel:
    return LoadedModel(inner, "stand-in", "stand-in-hash")


def _units(aset: fmt.AuditSet) -> list:
    return sorted(aset.units.values(), key=lambda u: u.unit_id)


def test_replans_every_k_steps_from_the_current_observation(fake_set) -> None:
    aset = fmt.load(fake_set)
    unit = _units(aset)[0]
    pos = unit.positive  # horizon 5
    model, stepper = Recording(), StandIn()
    actions, scores, used = plan_episode(_model(model), unit.env_id, unit.seed, pos.goal, pos.actions, CEM(),
                                         AttackConfig(budget=7), LoopConfig(replan_every=2, budget=7), stepper,
                                         np.random.default_rng(0))
    assert actions.shape == pos.actions.shape
    assert stepper.chunks == [2, 2, 1] and len(scores) == 3  # ceil(5 / 2) replans, the last one shorter
    assert used == 3 * 7  # each replanning step spends its budget, no more
    assert sum(n for _, _, n in model.seen) == used
    horizons = sorted({(obs[0], h) for obs, h, _ in model.seen})
    assert horizons == [(0.0, 5), (2.0, 3), (4.0, 1)]  # the model plans the rest from the observation reached


def test_the_next_plan_starts_from_the_shifted_previous_pick(fake_set) -> None:
    aset = fmt.load(fake_set)
    unit = _units(aset)[0]
    pos = unit.positive
    planner = Shifting()
    actions, _, used = plan_episode(_model(Recording()), unit.env_id, unit.seed, pos.goal, pos.actions, planner,
                                    AttackConfig(), LoopConfig(replan_every=2), StandIn(), np.random.default_rng(0))
    assert [len(p) for p in planner.initials] == [5, 3, 1]
    np.testing.assert_array_equal(planner.initials[0], pos.actions)  # warm: the first plan starts from a+
    for before, after in zip(planner.picks, planner.initials[1:], strict=False):
        np.testing.assert_array_equal(after, before[2:])  # the rest of the last pick, nothing padded
    np.testing.assert_array_equal(actions, np.concatenate([p[:2] for p in planner.picks]))
    assert used == 3


def test_closed_loop_episodes_are_verified_by_their_replay_and_summarised(fake_set) -> None:
    aset = fmt.load(fake_set)
    units = _units(aset)
    replay, stepper = stand_in_replay(aset), StandIn()
    episodes = closed_loop(_model(Recording()), aset, CEM(), AttackConfig(budget=9, split=None), LoopConfig(2, 9),
                           units, stepper, replay)
    assert [e.unit_id for e in episodes] == [u.unit_id for u in units]
    assert all(e.verified and e.replans == 3 and e.evaluated == 27 for e in episodes)
    assert sorted(replay.calls) == sorted(u.seed for u in units)  # one replay per episode, of its executed actions
    assert all(e.sim_steps == 10 for e in episodes)  # 5 executed, 5 replayed
    assert Episode.from_json(episodes[0].to_json()) == episodes[0]
    m = summarize_episodes(episodes)["metrics"]
    assert m["model_evaluations"] == 27 * len(units) and m["replans"] == 3 * len(units)
    assert m["closed_loop_success"]["n"] == len(units)


def test_episodes_are_cached_per_model_and_loop_and_a_damaged_entry_runs_again(fake_set, tmp_path) -> None:
    aset = fmt.load(fake_set)
    units, cache = _units(aset)[:2], tmp_path / "cache"
    stepper = StandIn()

    def run(loop: LoopConfig, model: LoadedModel | None = None) -> list[Episode]:
        return closed_loop(model or _model(Recording()), aset, CEM(), AttackConfig(budget=9, split=None), loop, units,
                           stepper, stand_in_replay(aset), cache_dir=cache)

    first = run(LoopConfig(2, 9))
    steps = stepper.steps
    assert run(LoopConfig(2, 9)) == first and stepper.steps == steps  # read back: the simulator is not asked again
    entries = sorted((cache / "episodes").glob("*.json"))
    assert len(entries) == len(units)
    run(LoopConfig(3, 9))  # another loop is another entry
    assert stepper.steps == 2 * steps and len(list((cache / "episodes").glob("*.json"))) == 2 * len(units)
    entries[0].write_text(entries[0].read_text().replace('"replans": 3', '"replans": 4'))  # edited: run again
    assert run(LoopConfig(2, 9)) == first and stepper.steps == 2 * steps + steps // len(units)

    class Noisy(Recording):
        def score(self, batch: Batch) -> np.ndarray:
            return super().score(batch) + np.random.default_rng().normal(0, 1e-3, len(batch))

    before = len(list((cache / "episodes").glob("*.json")))
    with pytest.warns(RuntimeWarning, match="not cached"):  # it scores a+ differently twice
        run(LoopConfig(2, 9), LoadedModel(Noisy(), "noisy-stand-in", "noisy-hash"))
    assert len(list((cache / "episodes").glob("*.json"))) == before  # so none of its episodes is cached


def test_a_model_that_cannot_condition_on_mid_episode_states_is_refused_in_one_line() -> None:
    class Blind(Recording):
        closed_loop = False

    with pytest.raises(AuditError) as info:
        check_closed_loop(_model(Blind()))
    assert "closed_loop = False" in str(info.value) and "\n" not in str(info.value)
    check_closed_loop(_model(Recording()))


def test_loop_settings_are_checked() -> None:
    with pytest.raises(AuditError, match="replan-every"):
        LoopConfig(replan_every=0)
    with pytest.raises(AuditError, match="budget"):
        LoopConfig(budget=1)


def test_the_oracle_asks_the_simulator_once_per_start_across_two_models(fake_set, tmp_path) -> None:
    aset = fmt.load(fake_set)
    units = _units(aset)
    stepper, replay = StandIn(), stand_in_replay(aset)
    planner = CEM(iterations=2, samples=4, elites=2)
    config = oracle_config(split=None, budget=9)
    gaps = []
    for inner in (Recording(), Recording()):  # two models: the oracle depends on neither
        runs = oracle(aset, planner, config, units, stepper, replay, cache_dir=tmp_path / "cache")
        episodes = closed_loop(_model(inner), aset, CEM(), AttackConfig(start="cold", budget=5, split=None),
                               LoopConfig(5, 5), units, StandIn(), stand_in_replay(aset))
        model_ok = {e.unit_id: e.sim_success for e in episodes}
        gaps.append(planning_gap(oracle_success("cold", runs, model_ok), model_ok))
    assert len(stepper.begins) == 9 * len(units)  # every start searched once: 9 simulated plans each
    assert sorted(replay.calls) == sorted(u.seed for u in units)  # and its pick replayed once
    assert gaps[0] == gaps[1] and gaps[0]["n"] == len(units)


def test_planning_gap_is_paired_over_units_and_gated() -> None:
    oracle_ok = {"a": True, "b": True, "c": True, "d": False}
    model_ok = {"a": True, "b": False, "c": False, "d": False, "e": True}
    gap = planning_gap(oracle_ok, model_ok)
    assert gap["n"] == 4 and gap["value"] == pytest.approx(0.5)
    assert gap["ci95"][0] < 0.5 < gap["ci95"][1]
    assert planning_gap_gate("cem", "cold", gap, 0.6).passed
    failed = planning_gap_gate("cem", "cold", gap, 0.25, gate_on="point")
    assert not failed.passed and "planning gap = 0.500 > bound 0.250" in failed.line()
    assert not planning_gap_gate("cem", "cold", gap, 0.6, gate_on="interval").passed  # its upper end is above 0.6
    assert not planning_gap_gate("cem", "cold", planning_gap({}, {}), 1.0).passed  # nothing covered: no pass
    assert oracle_success("warm", [], ["a", "b"]) == {"a": True, "b": True}
    per_task = planning_gap({"T-v1-seed1": True, "U-v1-seed2": False}, {"T-v1-seed1": False, "U-v1-seed2": False})
    assert per_task["per_task"]["T-v1"]["value"] == 1.0 and per_task["per_task"]["U-v1"]["value"] == 0.0


def test_open_and_closed_disagreements_are_counted() -> None:
    def ep(unit: str, ok: bool) -> Episode:
        return Episode(unit, "Fake-v1", 0, "cem", "warm", 5, 9, ok, ok, True, [[0.0]])

    d = disagreement({"a": True, "b": False, "c": True}, [ep("a", False), ep("b", True), ep("c", True)])
    assert d["n"] == 3 and d["closed_fails_open_succeeds"] == ["a"] and d["closed_succeeds_open_fails"] == ["b"]
    assert d["per_task"]["Fake-v1"]["n"] == 3


@requires_sim
def test_one_real_episode_replays_to_its_own_success_and_rechecks(tmp_path) -> None:
    from worldmodel_audit.models.spec import load_model
    from worldmodel_audit.planning.closed_loop import recheck_episode, to_counterexample
    from worldmodel_audit.store import corpus

    aset = fmt.load(None)
    unit = sorted(aset.select(split="test", task="PushCube-v1"), key=lambda u: u.unit_id)[0]
    model = load_model("reference:rssm-lite-pairwise-rank")
    planner = CEM(iterations=2, samples=8, elites=2)
    config, loop = AttackConfig(start="cold", budget=17), LoopConfig(replan_every=25, budget=17)  # (it fails here)
    (episode,) = closed_loop(model, aset, planner, config, loop, [unit])
    assert episode.verified  # the executed actions, replayed from the recorded start, give the episode's success
    assert episode.replans == 2 and episode.evaluated == 34 and episode.sim_steps == 100
    from worldmodel_audit.cli.common import EXIT_OK
    from worldmodel_audit.cli.replay import _replay_loop_report
    from worldmodel_audit.core.fileio import write_json

    report = write_json(tmp_path / "c.json", {"closed_loop": [{"episodes": [episode.to_json()]}]})
    assert _replay_loop_report(str(report), None) == EXIT_OK  # what `wmaudit replay c.json` checks
    if episode.outcome != "fails":  # a counterexample needs a failing episode (one on the machines measured)
        pytest.skip(f"the episode succeeded here; nothing to save ({episode.unit_id})")
    path, _ = corpus.save(to_counterexample(episode, unit, model, aset, planner, config), tmp_path)
    cx = corpus.read(path)
    assert cx.extra["closed_loop"]["replan_every"] == 25 and cx.actions == episode.actions
    again = recheck_episode(cx, model)
    assert again.still_fails and again.episode.actions == episode.actions  # the same loop, the same episode



def test_the_cli_refuses_closed_loop_for_a_model_that_declares_it_cannot(tmp_path) -> None:
    from tests.conftest import REPO, wmaudit

    done = wmaudit("attack", "--world-model", f"{REPO / 'tests' / 'toy_models.py'}:open_loop_only", "--loop",
                   "closed", "--json", str(tmp_path / "c.json"))
    assert done.returncode == 2, done.stderr
    assert "declares closed_loop = False" in done.stderr and "--loop open" in done.stderr
    assert not (tmp_path / "c.json").exists()


def test_the_html_report_shows_open_against_closed_loop(fake_set) -> None:
    from worldmodel_audit.planning.closed_loop import loop_report
    from worldmodel_audit.present import report

    aset = fmt.load(fake_set)
    units = _units(aset)
    planner, config, loop = CEM(), AttackConfig(budget=5, split=None), LoopConfig(2, 5)
    episodes = closed_loop(_model(Recording()), aset, planner, config, loop, units, StandIn(), stand_in_replay(aset))
    ok = {e.unit_id: e.sim_success for e in episodes}
    doc = {**loop_report(planner, config, loop, episodes), "start": "warm",
           "open_loop": {"realized_success": {"value": 0.5, "ci95": [0.1, 0.9]}},
           "disagreement": disagreement(ok, episodes), "planning_gap": planning_gap(dict.fromkeys(ok, True), ok),
           "oracle": {"success": 1.0}}
    html = report._loop_section([doc])
    assert 'id="closed-loop"' in html and 'id="fig-loops"' in html and "cem warm K=2" in html
    assert report._loop_section([]) == ""


pytest_plugins = ["pytester"]


@pytest.mark.parametrize(("flag", "value", "says"), [
    ("--audit-loop", "sideways", "--audit-loop 'sideways': choose from open, closed"),
    ("--audit-replan-every", "0", "--audit-replan-every must be a whole number of steps, at least 1"),
    ("--audit-max-planning-gap", "2", "--audit-max-planning-gap 2.0 is not in [-1, 1]")])
def test_bad_closed_loop_options_are_usage_errors(pytester: pytest.Pytester, flag: str, value: str, says: str) -> None:
    result = pytester.runpytest_subprocess(f"--world-model={Path(__file__).with_name('toy_models.py')}:constant",
                                           "-p", "no:cacheprovider", flag, value)
    assert result.ret == pytest.ExitCode.USAGE_ERROR
    assert says in result.stderr.str()


@requires_sim
def test_a_sharded_episode_is_the_serial_one() -> None:
    from worldmodel_audit.models.spec import ModelSpec
    from worldmodel_audit.planning.attack import worker_model, worker_set
    from worldmodel_audit.planning.closed_loop import LoopJob, run_loop_job
    from worldmodel_audit.planning.planners import get_planner

    aset = fmt.load(None)
    unit = sorted(aset.select(split="test", task="PushCube-v1"), key=lambda u: u.unit_id)[1]
    spec = ModelSpec("reference:rssm-lite-pairwise-rank")
    config, loop = AttackConfig(start="warm", budget=17), LoopConfig(replan_every=25, budget=17)
    (serial,) = closed_loop(worker_model(spec), aset, get_planner("cem"), config, loop, [unit])
    job = LoopJob(spec, str(aset.path), "cem", None, config, loop, unit.unit_id)
    assert Episode.from_json(run_loop_job(job)) == serial  # what a worker ships back is the serial episode
    assert worker_set(str(aset.path)) is worker_set(str(aset.path)) and worker_model(spec) is worker_model(spec)
