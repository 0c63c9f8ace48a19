"""An interrupted closed-loop evaluation resumes from its progress.json: the same episodes, only the missing ones
planned again, and a folder of another evaluation refused."""

import json

import pytest
from oracle_model import OracleWorldModel
from test_mpc import wall_evaluator, wall_oracle

from ddpwm.planning.cem import CEMPlanner
from ddpwm.planning.progress import FILE_NAME

SMALL = dict(planner=CEMPlanner(horizon=5, num_samples=30, num_elites=5, iterations=2), episodes=4,
             batch_episodes=2, step_budget=50)


class Interrupted(Exception):
    pass


class Counting:
    """The oracle, counting its rollouts and raising ``Interrupted`` at rollout number ``stop_at`` (a kill)."""

    def __init__(self, model: OracleWorldModel, stop_at: int | None = None) -> None:
        self.model, self.stop_at, self.rollouts = model, stop_at, 0

    def __getattr__(self, name):
        return getattr(self.model, name)

    def rollout(self, *args, **kwargs):
        self.rollouts += 1
        if self.stop_at is not None and self.rollouts >= self.stop_at:
            raise Interrupted
        return self.model.rollout(*args, **kwargs)


def small(**kw):
    return wall_evaluator(**{**SMALL, **kw})


def test_an_interrupted_run_resumes_with_the_same_episodes(tmp_path):
    whole = small().run(wall_oracle())
    assert len(whole["episodes"]) == 4
    calls_whole = Counting(wall_oracle())
    small().run(calls_whole)

    killed = Counting(wall_oracle(), stop_at=calls_whole.rollouts - 2)  # late in the second batch
    with pytest.raises(Interrupted):
        small().run(killed, out_dir=tmp_path)
    saved = json.loads((tmp_path / FILE_NAME).read_text())
    done = [e["index"] for e in saved["episodes"]]
    assert done and len(done) < 4 and {0, 1} <= set(done)  # the first batch ended before the kill

    rest = Counting(wall_oracle())
    resumed = small().run(rest, out_dir=tmp_path)
    assert [e["index"] for e in resumed["episodes"]] == [0, 1, 2, 3]
    assert [e["actions"] for e in resumed["episodes"]] == [e["actions"] for e in whole["episodes"]]
    assert resumed["metrics"]["success_rate"] == whole["metrics"]["success_rate"]
    assert 0 < rest.rollouts < calls_whole.rollouts  # only the episodes without a record were planned again
    # the decisions of both processes are in the times, the killed one's up to its last finished episode
    assert len(resumed["decision_times"]) == len(saved["decision_times"]) + rest.rollouts // 2

    # run again: nothing left to plan, the same result
    idle = Counting(wall_oracle())
    again = small().run(idle, out_dir=tmp_path)
    assert idle.rollouts == 0 and again["episodes"] == resumed["episodes"]


def test_more_episodes_continue_a_shorter_run(tmp_path):
    first = small(episodes=2).run(wall_oracle(), out_dir=tmp_path)
    rest = Counting(wall_oracle())
    longer = small().run(rest, out_dir=tmp_path)
    assert longer["episodes"][:2] == first["episodes"] and len(longer["episodes"]) == 4
    shorter = small(episodes=1).run(wall_oracle(), out_dir=tmp_path)
    assert shorter["episodes"] == first["episodes"][:1]
    assert len(json.loads((tmp_path / FILE_NAME).read_text())["episodes"]) == 4  # none dropped from the file


def test_another_evaluation_in_the_folder_is_refused(tmp_path):
    small(episodes=1).run(wall_oracle(), out_dir=tmp_path, key={"checkpoint": "a.ckpt"})
    with pytest.raises(ValueError, match=r"another evaluation: settings.step_budget_env_steps: progress.json 50, "
                                         r"this run 25"):
        small(episodes=1, step_budget=25).run(wall_oracle(), out_dir=tmp_path, key={"checkpoint": "a.ckpt"})
    with pytest.raises(ValueError, match=r"checkpoint: progress.json 'a.ckpt', this run 'b.ckpt'"):
        small(episodes=1).run(wall_oracle(), out_dir=tmp_path, key={"checkpoint": "b.ckpt"})
    # resume=False plans every episode again and replaces the file
    rest = Counting(wall_oracle())
    small(episodes=1, step_budget=25).run(rest, out_dir=tmp_path, resume=False, key={"checkpoint": "a.ckpt"})
    assert rest.rollouts > 0
    saved = json.loads((tmp_path / FILE_NAME).read_text())
    assert saved["key"]["settings"]["step_budget_env_steps"] == 25


def test_a_file_from_before_the_newer_settings_resumes_when_they_keep_their_old_behaviour(tmp_path):
    """A progress.json written before CEM's colored noise and ``proprio_dims`` existed lacks them: a run with white
    noise and the whole proprio term continues it; a run with colored noise is refused, naming the setting."""
    first = small(episodes=2).run(wall_oracle(), out_dir=tmp_path)
    path = tmp_path / FILE_NAME
    saved = json.loads(path.read_text())
    for k in ("noise_beta", "noise_substeps"):
        del saved["key"]["settings"]["planner"][k]
    del saved["key"]["settings"]["proprio_dims"]
    path.write_text(json.dumps(saved))
    rest = Counting(wall_oracle())
    longer = small().run(rest, out_dir=tmp_path)
    assert longer["episodes"][:2] == first["episodes"] and len(longer["episodes"]) == 4 and rest.rollouts > 0
    path.write_text(json.dumps(saved))
    colored = CEMPlanner(horizon=5, num_samples=30, num_elites=5, iterations=2, noise_beta=2.0, noise_substeps=5)
    with pytest.raises(ValueError, match=r"settings.planner.noise_beta: progress.json 0.0, this run 2.0"):
        small(planner=colored).run(wall_oracle(), out_dir=tmp_path)


def test_a_broken_progress_file_is_named(tmp_path):
    (tmp_path / FILE_NAME).write_text('{"episodes": [')
    with pytest.raises(ValueError, match=rf"{tmp_path / FILE_NAME} is not a readable evaluation progress file.*"
                                         r"resume=false"):
        small(episodes=1).run(wall_oracle(), out_dir=tmp_path)
    (tmp_path / FILE_NAME).write_text('{"format": "something else"}')
    with pytest.raises(ValueError, match=r"format \('something else', None\), expected \('ddpwm-mpc-progress', 1\)"):
        small(episodes=1).run(wall_oracle(), out_dir=tmp_path)


class Meter:
    def __init__(self):
        self.n = 0

    def state_dict(self):
        return {"n": self.n}

    def load_state_dict(self, state):
        self.n += state["n"]


def test_meters_are_saved_and_restored(tmp_path):
    m = Meter()
    m.n = 7
    small(episodes=1).run(wall_oracle(), out_dir=tmp_path, meters={"m": m})
    assert json.loads((tmp_path / FILE_NAME).read_text())["meters"] == {"m": {"n": 7}}
    again = Meter()
    small(episodes=1).run(wall_oracle(), out_dir=tmp_path, meters={"m": again})
    assert again.n == 7


def test_status_says_how_far_a_run_is(tmp_path, capsys):
    from ddpwm.planning import status

    small(episodes=2).run(wall_oracle(), out_dir=tmp_path / "run", key={"checkpoint": "a.ckpt"})
    status.main([str(tmp_path / "run"), str(tmp_path)])
    lines = capsys.readouterr().out.splitlines()
    saved = json.loads((tmp_path / "run" / FILE_NAME).read_text())
    wins = sum(e["success"] for e in saved["episodes"])
    assert lines[0].startswith(f"{tmp_path / 'run'}: 2 episodes planned, {wins} successes, ")
    assert lines[0].endswith("checkpoint a.ckpt")
    assert lines[1] == f"{tmp_path}: no {FILE_NAME} (not started, or not a run folder)"
