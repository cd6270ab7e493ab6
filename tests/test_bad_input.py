"""Bad input is a one-line error, never a traceback or a silent default: options out of
range, options that conflict with a resumed or evaluated run, broken or mistyped config
files, refused checkpoints and output folders. Each case runs `scenerep.cli.main`
in-process and checks the exit status (2), the single `error:` line naming the option or
key and what it takes, and that nothing was written."""

from __future__ import annotations

import dataclasses
import json
import shutil
import typing
from fractions import Fraction
from pathlib import Path

import pytest
import torch

from scenerep.agents.dt import DTConfig
from scenerep.agents.ppo import PPOConfig
from scenerep.agents.sac import SACConfig
from scenerep.cli import main
from scenerep.registry import CONFIG_CLASSES, make_trainer
from scenerep.runs import read_run_config
from scenerep.training.config import SB3_AGENT, TrainConfig

ROOT = Path(__file__).resolve().parents[1]
STEPS = 60


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """One tiny finished run (mst on overtake, 60 steps, frame skip 3, no best checkpoint)."""
    run = tmp_path_factory.mktemp("trained") / "run"
    train = TrainConfig(agent="mst", scenario="overtake", steps=STEPS, frame_skip=3, overlap=False, log_every=20,
                        checkpoint_every=1)
    agent = SACConfig(warmup_steps=20, batch_size=8, buffer_size=200, width=16, heads=2, critic_hidden=(16,),
                      actor_hidden=(16,))
    make_trainer(train, agent, run, progress=False).train()
    return run


@pytest.fixture
def run(trained, tmp_path) -> Path:
    """A copy of the trained run, for a test to resume, evaluate or damage."""
    return Path(shutil.copytree(trained, tmp_path / "run"))


def _tree(root: Path) -> dict[str, tuple[int, int]]:
    """Every path under `root` with its size and modification time."""
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(root.rglob("*"))}


def _fails(argv: list[str], tmp_path: Path, capsys, *expected: str) -> str:
    """Run `argv`; check exit status 2, one `error:` line holding `expected`, no
    traceback, and no file under `tmp_path` created, changed or removed."""
    capsys.readouterr()
    before = _tree(tmp_path)
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse's errors exit from parse_args
        code = exc.code
    err = capsys.readouterr().err
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert "Traceback" not in err
    for text in expected:
        assert text in lines[0], (text, lines[0])
    assert _tree(tmp_path) == before, "a rejected command wrote files"
    return lines[0]


# ------------------------------------------------------- numbers out of range: parse time
OUT = "{tmp}/new"
RANGE_CASES = [
    (["train", "--steps", "0"], "--steps", "an integer >= 1, got 0"),
    (["train", "--steps", "-5"], "--steps", ">= 1, got -5"),
    (["train", "--warmup-steps", "-1"], "--warmup-steps", ">= 0"),
    (["train", "--flow-scale", "-1"], "--flow-scale", "a number > 0"),
    (["train", "--frame-skip", "0"], "--frame-skip", ">= 1"),
    (["train", "--log-every", "0"], "--log-every", ">= 1"),
    (["train", "--checkpoint-every", "0"], "--checkpoint-every", ">= 1"),
    (["train", "--threads", "-1"], "--threads", ">= 0"),
    (["train", "--batch-size", "0"], "--batch-size", ">= 1"),
    (["train", "--batch-size", "abc"], "--batch-size", "an integer >= 1, got 'abc'"),
    (["train", "--lr", "0"], "--lr", "a number > 0"),
    (["train", "--lr", "-0.001"], "--lr", "> 0"),
    (["train", "--lr", "nan"], "--lr", "> 0"),
    (["train", "--gamma", "1.5"], "--gamma", "in [0, 1]"),
    (["train", "--gamma", "-0.1"], "--gamma", "in [0, 1]"),
    (["train", "--tau", "0"], "--tau", "in (0, 1]"),
    (["train", "--tau", "1.5"], "--tau", "in (0, 1]"),
    (["train", "--init-alpha", "0"], "--init-alpha", "> 0"),
    (["train", "--critic-hidden", "16", "0"], "--critic-hidden", ">= 1"),
    (["train", "--agent", "ppo", "--clip", "1"], "--clip", "in (0, 1)"),
    (["train", "--agent", "dt", "--dropout", "1"], "--dropout", "in [0, 1)"),
    (["train", "--backend", "carla"], "--backend", "'highway', 'smarts'"),
    (["train", "--agent", "rdm"], "--agent", "'scenerep'"),
    (["train", "--drivers", "courage=0,1"], "--drivers", "'courage'", "valid: speed_factor"),
    (["train", "--drivers", "ignore_foe_prob=0.5,1.5"], "--drivers", "in [0, 1]"),
    (["train", "--drivers", "ignore_foe_prob"], "--drivers", "FIELD=LOW,HIGH"),
    (["evaluate", "--agent", "rdm", "--episodes", "0"], "--episodes", ">= 1"),
    (["evaluate", "--agent", "rdm", "--episodes", "-3"], "--episodes", ">= 1"),
    (["evaluate", "--agent", "rdm", "--flow-scale", "0"], "--flow-scale", "> 0"),
    (["evaluate", "--agent", "rdm", "--render", "-1"], "--render", ">= 0"),
    (["evaluate", "--agent", "rdm", "--frame-skip", "0"], "--frame-skip", ">= 1"),
    (["evaluate", "--agent", "rdm", "--drivers", "min_gap=3,1"], "--drivers", "low <= high"),
    (["bench", "env", "--steps", "0"], "--steps", ">= 1"),
    (["bench", "env", "--flow-scale", "0"], "--flow-scale", "> 0"),
    (["bench", "env", "--backend", "carla"], "--backend", "'highway', 'smarts'"),
    (["render-state", "--every", "0"], "--every", ">= 1"),
    (["render-state", "--size", "4"], "--size", ">= 8"),
]


@pytest.mark.parametrize(("argv", "expected"), [(a, e) for a, *e in RANGE_CASES],
                         ids=[" ".join(a[:1] + a[-2:]) for a, *_ in RANGE_CASES])
def test_out_of_range_options_fail_at_parse_time(argv, expected, tmp_path, capsys):
    out = ["--out", OUT.format(tmp=tmp_path)] if argv[0] in ("train", "evaluate", "render-state") else []
    _fails([*argv, *out], tmp_path, capsys, *expected)


def test_the_python_api_checks_the_same_ranges():
    """The ranges live on the dataclasses: building one out of range fails too."""
    for build, message in ((lambda: TrainConfig(steps=0), "steps must be >= 1, got 0"),
                           (lambda: SACConfig(tau=0.0), "tau must be in (0, 1], got 0.0"),
                           (lambda: SACConfig(gamma=1.01), "gamma must be in [0, 1]"),
                           (lambda: PPOConfig(lr=-1.0), "lr must be > 0"),
                           (lambda: DTConfig(batch_size=0), "batch_size must be >= 1"),
                           (lambda: TrainConfig(backend="carla"), "unknown backend 'carla'; valid: highway, smarts")):
        with pytest.raises(ValueError) as info:
            build()
        assert message in str(info.value)


def test_every_number_field_has_one_range():
    """Every int / float field of a settings class has a range, and an option several
    agents share (`--lr`, `--batch-size`, ...) has the same one for all of them."""
    limits: dict[str, object] = {}
    for cls in (TrainConfig, *CONFIG_CLASSES):
        hints = typing.get_type_hints(cls)
        numbers = {f.name for f in dataclasses.fields(cls)
                   if hints[f.name] in (int, float) or typing.get_origin(hints[f.name]) is tuple}
        assert set(cls.LIMITS) == numbers, cls.__name__
        for name, limit in cls.LIMITS.items():
            assert limits.setdefault(name, limit) == limit, name


# ------------------------------------------------ options against a resumed or evaluated run
RUN_CASES = [
    (["train", "--resume", "--agent", "scenerep"], "--agent scenerep (run: mst)"),
    (["train", "--resume", "--scenario", "left_turn"], "--scenario left_turn (run: overtake)"),
    (["train", "--resume", "--frame-skip", "2"], "--frame-skip 2 (run: 3)"),
    (["train", "--resume", "--lr", "0.001"], "--lr 0.001 (run: 0.0001)"),
    (["train", "--resume", "--critic-hidden", "32"], "--critic-hidden 32 (run: 16)"),
    (["train", "--resume", "--flow-scale", "0.5"], "--flow-scale 0.5 (run: unset)"),
    (["train", "--resume", "--clip", "0.1"], "--clip 0.1 (not a setting of agent 'mst')"),
    (["train", "--resume"], f"already trained {STEPS} of {STEPS} steps; pass --steps N (> {STEPS})"),
    (["train", "--resume", "--steps", "40"], f"already trained {STEPS} steps", f"--steps N (> {STEPS})"),
    (["evaluate", "--episodes", "1", "--agent", "rdm"], "--agent rdm and --run"),
    (["evaluate", "--episodes", "1", "--frame-skip", "2"], "--frame-skip 2 differs", "frame skip 3"),
]


@pytest.mark.parametrize(("argv", "expected"), [(a, e) for a, *e in RUN_CASES],
                         ids=[" ".join(a[:1] + a[2:]) for a, *_ in RUN_CASES])
def test_options_that_contradict_the_run_are_errors(argv, expected, run, tmp_path, capsys):
    where = ["--out", str(run)] if argv[0] == "train" else ["--run", str(run), "--out", str(tmp_path / "ev")]
    _fails([*argv, *where], tmp_path, capsys, *expected)


def test_resume_applies_steps_and_reports_no_best_checkpoint(run, capsys):
    assert main(["train", "--out", str(run), "--resume", "--steps", str(STEPS + 9), "--agent", "mst",
                 "--frame-skip", "3"]) == 0  # options equal to the run's are no conflict
    printed = capsys.readouterr().out
    assert f"trained {STEPS + 9} steps" in printed
    assert "no best checkpoint yet" in printed and "at step -1" not in printed
    assert json.loads((run / "config.json").read_text())["train"]["steps"] == STEPS + 9


# ------------------------------------------------------------- config files checked on load
CONFIG_CASES = [
    ("agent", "batch_size", "32", 'agent.batch_size must be an integer, got string "32"'),
    ("train", "frame_skip", 2.0, "train.frame_skip must be an integer, got number 2.0"),
    ("agent", "lr", [0.001], "agent.lr must be a number, got list [0.001]"),
    ("train", "steps", True, "train.steps must be an integer, got boolean true"),
    ("agent", "critic_hidden", 16, "agent.critic_hidden must be a list of integers, got integer 16"),
    ("train", "nosuch", 1, "unknown TrainConfig key train.nosuch"),
    ("agent", "bach_size", 8, "unknown SACConfig key agent.bach_size (did you mean agent.batch_size?)"),
    ("agent", "gamma", 2, "agent: gamma must be in [0, 1], got 2.0"),
    ("train", "agent", "rdm", "train.agent: unknown learned agent 'rdm'"),
]


@pytest.mark.parametrize("command", ["evaluate", "resume"])
@pytest.mark.parametrize(("section", "key", "value", "expected"), CONFIG_CASES,
                         ids=[f"{s}.{k}" for s, k, *_ in CONFIG_CASES])
def test_a_mistyped_config_json_names_file_key_and_type(command, section, key, value, expected, run, tmp_path,
                                                        capsys):
    path = run / "config.json"
    config = json.loads(path.read_text())
    config[section][key] = value
    path.write_text(json.dumps(config, indent=2))
    argv = (["evaluate", "--run", str(run), "--episodes", "1", "--out", str(tmp_path / "ev")] if command == "evaluate"
            else ["train", "--out", str(run), "--resume", "--steps", str(STEPS + 20)])
    _fails(argv, tmp_path, capsys, str(path), expected)


@pytest.mark.parametrize("command", ["evaluate", "resume"])
def test_broken_json_names_the_file_and_line(command, run, tmp_path, capsys):
    path = run / "config.json"
    lines = path.read_text().splitlines()
    lines[2] = lines[2].rstrip(",")  # a missing comma on line 3
    path.write_text("\n".join(lines))
    argv = (["evaluate", "--run", str(run), "--episodes", "1"] if command == "evaluate"
            else ["train", "--out", str(run), "--resume", "--steps", str(STEPS + 20)])
    _fails(argv, tmp_path, capsys, f"{path}: not valid JSON", "line 4")


@pytest.mark.parametrize("config", sorted(ROOT.glob("results/**/config.json")), ids=lambda p: p.parent.name)
def test_committed_runs_still_load(config):
    """The README's runs under results/ (saved by older code, some lacking newer keys)."""
    raw, train, agent = read_run_config(config.parent, "missing")
    if train.agent == SB3_AGENT:  # its `agent` section is SB3Config's, checked by `scenerep.sb3`
        agent = pytest.importorskip("scenerep.sb3").SB3Config.from_dict(agent, str(config), "agent")
    assert train.agent == raw["train"]["agent"] and type(agent).from_dict(agent.to_dict()) == agent


def test_every_settings_class_round_trips_through_json():
    for cfg in (TrainConfig(), SACConfig(critic_hidden=(16, 8)), PPOConfig(), DTConfig()):
        assert type(cfg).from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


# ------------------------------------------------------------------- refused checkpoints
class Payload:
    """A class a safe checkpoint can never hold."""


@pytest.mark.parametrize("content", ["object", "truncated"])
@pytest.mark.parametrize("command", ["evaluate", "resume"])
def test_a_refused_checkpoint_is_one_line(command, content, run, tmp_path, capsys):
    agent_pt = run / "checkpoints" / "last" / "agent.pt"
    if content == "object":
        torch.save({"format": "scenerep-checkpoint", "thing": Payload(), "n": Fraction(1, 3)}, agent_pt)
        expected = ("holds objects other than tensors and plain data", "refused unrun")
    else:
        agent_pt.write_bytes(agent_pt.read_bytes()[:1000])
        expected = ("truncated or corrupt",)
    argv = (["evaluate", "--run", str(run), "--checkpoint", "last", "--episodes", "1"] if command == "evaluate"
            else ["train", "--out", str(run), "--resume", "--steps", str(STEPS + 20)])
    line = _fails(argv, tmp_path, capsys, str(agent_pt), *expected)
    assert "weights_only=False" not in line and "trust" not in line


def test_debug_shows_the_traceback(tmp_path):
    with pytest.raises(ValueError, match="not a training run"):
        main(["--debug", "evaluate", "--run", str(tmp_path / "nothing"), "--episodes", "1"])


# --------------------------------------------------------------------- evaluation outputs
def test_an_earlier_evaluation_is_kept_unless_overwrite(tmp_path, capsys):
    out = tmp_path / "ev"
    (out / "videos").mkdir(parents=True)
    (out / "eval.json").write_text('{"episodes": 99}\n')
    (out / "videos" / "episode_0007_success.gif").write_bytes(b"GIF89a")
    (out / "notes.txt").write_text("mine\n")
    argv = ["evaluate", "--agent", "rdm", "--scenario", "overtake", "--episodes", "1", "--out", str(out)]
    _fails(argv, tmp_path, capsys, f"--out {out} holds an earlier evaluation (eval.json, videos)", "--overwrite")
    assert main([*argv, "--overwrite"]) == 0
    assert json.loads((out / "eval.json").read_text())["episodes"] == 1
    assert not (out / "videos").exists()  # the earlier run's video is gone, not mixed in
    assert (out / "notes.txt").read_text() == "mine\n"  # what is not an evaluation output stays


@pytest.mark.parametrize(("out", "expected"), [("file", "is a file, not a folder"),
                                               ("file/sub", "cannot create the folder")])
def test_an_unusable_out_is_one_line(out, expected, tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    _fails(["evaluate", "--agent", "rdm", "--scenario", "overtake", "--episodes", "1", "--out",
            str(tmp_path / out)], tmp_path, capsys, f"--out {tmp_path / out}", expected)


def test_compile_for_an_agent_without_encoders_is_one_line(tmp_path, capsys):
    """`--compile` is for the SAC family's encoders: PPO's is refused before a folder is made."""
    _fails(["train", "--agent", "ppo", "--compile", "--out", str(tmp_path / "new")], tmp_path, capsys,
           "--compile: agent 'ppo' has no encoders to compile", "valid: scenerep")
