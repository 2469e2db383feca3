"""Everyday use: config files, TensorBoard event files of a run, the time estimate, and checkpoints
by the clock (mid-chunk) that resume bitwise."""
import csv
import json
import os
import shutil
import sys

import pytest

import trainer_fakes as fakes
from boxd_mjx.training import checkpoint, pacing, scoring, tensorboard, trainer

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
from boxd_mjx.tools import train  # noqa: E402



@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    config = fakes.small_config(tmp_path_factory.mktemp("whole"), steps=120, checkpoint_every=40, progress_every=10)
    logs = []
    result = fakes.run(config, logs)
    return result, logs


def _eval_iqms(run_dir):
    rows = list(csv.DictReader(open(os.path.join(run_dir, "eval.csv"))))
    steps = sorted({int(r["step"]) for r in rows})
    return [(s, scoring.iqm([float(r["return"]) for r in rows if int(r["step"]) == s])) for s in steps]


def test_a_run_writes_tensorboard_events_equal_to_its_csvs(uninterrupted):
    result, _ = uninterrupted
    scalars = tensorboard.read_scalars(os.path.join(result.run_dir, "tb"))
    assert [(s, pytest.approx(v)) for s, v in _eval_iqms(result.run_dir)] == scalars["eval/iqm"]
    assert [s for s, _ in scalars["charts/seed_steps_per_s"]] == [40, 80, 120]
    assert {f"eval/return/seed_{s}" for s in result.summary["seeds"]} <= set(scalars)


def test_the_first_piece_gives_an_estimate_of_the_whole_run(uninterrupted):
    _, logs = uninterrupted
    (line,) = [line for line in logs if line.startswith("estimate: about")]
    assert "3 seeds x 120 steps" in line and "3 evaluations" in line


def test_without_the_bar_each_evaluation_logs_its_step_iqm_rate_and_eta(uninterrupted):
    result, logs = uninterrupted
    lines = [line for line in logs if line.startswith("step ")]
    assert [line.split(":")[0] for line in lines] == ["step 40/120", "step 80/120", "step 120/120"]
    for line, (_, iqm) in zip(lines, _eval_iqms(result.run_dir)):
        assert f"eval IQM {iqm:.1f} (IQM-std " in line and " seed-steps/s, " in line
    assert "ETA " in lines[0] and lines[-1].endswith("seed-steps/s, done")


def test_the_eta_is_known_from_the_first_warmup_piece():
    pace = pacing.Pace(warmup=100, total=1000, eval_every=250)
    pace.add(0, 10, 1.0)  # warm-up only: its rate stands in for updating, which runs the same step
    assert pace.eta(10) == pytest.approx(990 * 0.1)
    assert [pacing.format_duration(s) for s in (40, 720, 19_200, 7_200)] == ["40 s", "12 min", "5 h 20 min", "2 h"]


def test_eta_text_names_untimed_evaluations_instead_of_guessing():
    pace = pacing.Pace(warmup=100, total=1000, eval_every=250)
    assert pace.eta_text(0) is None
    pace.add(0, 10, 0.5)  # shorter than a timed piece: mostly its dispatch, so no ETA is shown yet
    assert pace.eta(10) is not None and not pace.settled and pace.eta_text(10) is None
    pace.add(10, 40, 4.0)  # a long piece: settled, at its 0.1 s per step
    # mid-chunk: the evaluations at 250, 500, 750 and 1000; at a chunk end before its evaluation: its own too
    assert [pace.evals_left(s, False) for s in (50, 250, 1000)] == [4, 4, 1]
    assert [pace.evals_left(s, True) for s in (50, 250, 1000)] == [4, 3, 0]
    assert pace.eta_text(50, False, fmt="{:.0f} s".format) == "95 s + 4 evals"  # 950 steps x 0.1 s
    pace.eval_s = 2.0
    assert pace.eta_text(50, False, fmt="{:.0f} s".format) == "103 s"  # and 4 evaluations of 2 s
    assert pace.eta_text(750, True, fmt=str) == str(250 * 0.1 + 2.0)
    short = pacing.Pace(warmup=100, total=1000, eval_every=250)
    short.add(100, 150, 0.5)  # no long piece, but a chunk's end: its time is whole
    assert short.settled and short.eta_text(250) is not None


def test_checkpoints_by_the_clock_land_mid_chunk_and_resume_bitwise(tmp_path, uninterrupted):
    whole, _ = uninterrupted
    config = fakes.small_config(tmp_path, steps=120, checkpoint_every=40, progress_every=10,
                                checkpoint_minutes=1e-9, keep_checkpoints=100)
    timed = fakes.run(config)
    assert fakes.tree_equal(timed.host_state(), whole.host_state())  # saving mid-chunk changes nothing
    run_dir = str(tmp_path / "run")
    steps = checkpoint.Checkpointer(run_dir, {}, create=False).steps()
    middle = [s for s in steps if s % 40]
    assert middle, steps  # checkpoints between the evaluations

    # Throw away everything after a mid-chunk checkpoint, as a crash there would, and resume from it.
    resume_at = middle[len(middle) // 2]
    for step in steps:
        if step > resume_at:
            shutil.rmtree(os.path.join(run_dir, "checkpoints", str(step)))
    resumed = fakes.run(config.replace(resume=run_dir))
    assert fakes.tree_equal(resumed.host_state(), whole.host_state())
    # TensorBoard shows each evaluation once: the first writer's later events are purged.
    scalars = tensorboard.read_scalars(os.path.join(run_dir, "tb"))
    assert [s for s, _ in scalars["eval/iqm"]] == [40, 80, 120]


def test_a_config_file_gives_the_defaults_and_flags_override_it(tmp_path):
    saved = fakes.small_config(tmp_path, algo="sac", seeds="3-4", steps=300).replace(resume="elsewhere")
    path = tmp_path / "run.json"
    path.write_text(json.dumps(saved.to_dict()))
    cfg = train.parse_args(["--config", str(path), "--steps", "500"])
    assert (cfg.algo, cfg.seeds, cfg.steps, cfg.warmup, cfg.resume) == ("sac", "3-4", 500, 40, None)

    yaml_path = tmp_path / "run.yaml"
    yaml_path.write_text("task: hopper-hop\nalgo: boxd-sac\nboxd_n: 10\n")
    cfg = train.parse_args([f"--config={yaml_path}"])
    assert (cfg.task, cfg.algo, cfg.boxd_n, cfg.steps) == ("hopper-hop", "boxd-sac", 10, 100_000)


@pytest.mark.parametrize("content, message", [
    (None, "cannot read it"),
    ("{not json", "not valid JSON"),
    ('{"stepz": 5}', "unknown fields ['stepz']"),
    ("[1, 2]", "must hold a mapping"),
])
def test_a_bad_config_file_is_a_clear_error_before_anything_runs(tmp_path, capsys, content, message):
    path = tmp_path / "bad.json"
    if content is not None:
        path.write_text(content)
    assert train.main(["--config", str(path)]) == 2
    assert message in capsys.readouterr().err


# --- the console ---------------------------------------------------------------------------------


def test_the_bar_shows_only_what_is_known(tmp_path, monkeypatch):
    """Before any rate or evaluation the bar names the phase and the first evaluation's step, never
    nan or '?'; a rate and an ETA once the rates settle (a long piece, or the first chunk's end), an
    IQM with the first evaluation."""
    from tqdm import tqdm

    shown = []
    original = tqdm.set_postfix_str
    monkeypatch.setattr(tqdm, "set_postfix_str", lambda self, s="", refresh=True: (shown.append(s), original(self, s, refresh)))
    config = fakes.small_config(tmp_path, steps=120, checkpoint_every=40, progress_every=10, progress=True)
    fakes.run(config)
    assert shown and not [s for s in shown if "nan" in s or "?" in s]
    assert shown[0] == "warm-up, first eval at 40"  # the first piece: nothing timed yet
    before_eval = [s for s in shown if "first eval at 40" in s]
    assert any("seed-steps/s, ETA " in s and "+ 3 evals" in s for s in before_eval)  # evaluations not timed yet
    assert {s.split("+ ")[1].split(",")[0] for s in before_eval if "+ " in s} == {"3 evals"}  # at 40, 80, 120
    assert any(s.startswith("warm-up, ") for s in before_eval) and not any("warm-up" in s for s in shown[-3:])
    assert "eval IQM" in shown[-1] and "evals" not in shown[-1]


def test_log_lines_are_written_above_the_bar_not_into_its_line(monkeypatch):
    import io

    from tqdm import tqdm

    stream = io.StringIO()
    events = []
    monkeypatch.setattr(sys, "stderr", stream)
    bar = tqdm(total=10, file=stream)
    bar.update(3)
    monkeypatch.setattr(tqdm, "clear", lambda self, nolock=False: events.append("clear"))
    monkeypatch.setattr(tqdm, "refresh", lambda self, nolock=False, lock_args=None: events.append("redraw"))
    pacing.beside_bars(lambda message: events.append(message))("estimate: about 1 min")
    assert events == ["clear", "estimate: about 1 min", "redraw"]
    bar.close()


def test_pieces_never_straddle_the_end_of_warmup_and_the_eta_holds_steady():
    """Every step costs 1 ms and every piece 0.2 s more (its dispatch), and the piece that reaches
    the end of warm-up half a second more again (a hiccup: another process, a collection). Every
    piece times one phase, the first updating piece is sized by the warm-up rate, and the blind
    first pieces stop counting once a longer one is timed, so from then on the ETA plus the time
    spent stays within 15 % of the true total. (A piece across the end of warm-up put the hiccup on
    its few updating steps, and a 10-step first updating piece its dispatch: ETAs several times too long.)"""
    pace = pacing.Pace(warmup=5000, total=40_000, eval_every=10_000)
    pace.eval_s = 0.0
    step, elapsed, pieces, estimates = 0, 0.0, {}, []
    while step < 40_000:
        end = min((step // 10_000 + 1) * 10_000, 40_000)
        piece = pacing.piece_length(pace, step, end, 1_000_000)
        assert not (step < 5000 < step + piece), (step, piece)
        seconds = 0.2 + piece * 1e-3 + (0.5 if step < 5000 <= step + piece else 0.0)
        if pieces:  # the program's first piece is not timed
            pace.add(step, piece, seconds)
        pieces[step], step, elapsed = piece, step + piece, elapsed + seconds
        if pace.eta_text(step) is not None and step < 40_000:  # the ETAs shown
            estimates.append((step, elapsed + pace.eta(step)))
    assert estimates and all(total == pytest.approx(elapsed, rel=0.15) for _, total in estimates), (elapsed, estimates)
    assert pieces[5000] > 1000  # the first updating piece: about 2 s, sized by the warm-up rate


class _ClockedProgram:
    """`program` on a simulated clock: a piece costs WARM_S a warm-up step and UPDATE_S an updating
    one. Synchronous: the piece runs while it is dispatched (XLA:CPU with host physics' callback);
    otherwise it runs on the device after the previous one, and its stats' gather waits for it."""

    WARM_S, UPDATE_S = 0.01, 0.03

    def __init__(self, program, warmup: int, synchronous: bool):
        self._program, self.warmup, self.synchronous = program, warmup, synchronous
        self.now = self.device_free = 0.0
        self.dispatched, self.finishes = 0, {}

    def __getattr__(self, name):
        return getattr(self._program, name)

    def perf_counter(self) -> float:
        return self.now

    def compiled(self):
        run_chunk, evaluate = self._program.compiled()

        def run_piece(state, steps):
            n = int(steps)
            warm = min(max(self.warmup - self.dispatched, 0), n)
            cost, self.dispatched = warm * self.WARM_S + (n - warm) * self.UPDATE_S, self.dispatched + n
            state, stats = run_chunk(state, steps)
            if self.synchronous:
                self.now += cost
            else:
                self.device_free = max(self.device_free, self.now) + cost
                self.finishes[id(stats)] = self.device_free
            return state, stats

        return run_piece, evaluate

    def gather(self, tree):
        self.now = max(self.now, self.finishes.pop(id(tree), self.now))
        return self._program.gather(tree)


@pytest.mark.parametrize("synchronous", [True, False])
def test_each_piece_is_timed_by_its_own_run_whether_dispatch_runs_it_or_not(tmp_path, monkeypatch, synchronous):
    """Two pieces are queued: where dispatching runs a piece, the time between two collections ran the
    next piece, so without moving each dispatch's time to its own piece the last warm-up piece was
    charged an updating piece's cost (and a 10-step piece a 2-second one's). Both ways, the measured
    rates are the pieces' own."""
    import types

    config = fakes.small_config(tmp_path, steps=120, checkpoint_every=40, progress_every=10)
    clocked = _ClockedProgram(fakes.shared_program(config), config.warmup, synchronous)
    monkeypatch.setattr(trainer, "time", types.SimpleNamespace(perf_counter=clocked.perf_counter))
    result = trainer.run(config, program=clocked, log=lambda _: None)
    seeds = len(result.summary["seeds"])
    assert result.summary["timing"]["warmup_seed_steps_per_s"] == pytest.approx(seeds / clocked.WARM_S)
    assert result.summary["timing"]["update_seed_steps_per_s"] == pytest.approx(seeds / clocked.UPDATE_S)
