"""`make demo`: train scenerep briefly on left_turn, evaluate it on the test split, render an
episode. A few minutes on two CPU cores."""

from __future__ import annotations

from pathlib import Path

from scenerep.agents.sac import SACConfig
from scenerep.evaluation import evaluate, format_table
from scenerep.registry import make_trainer
from scenerep.runs import load_run_policy
from scenerep.training.config import TrainConfig


def demo(out: Path) -> int:
    """Train (2000 steps, resumable), evaluate 5 test episodes, write one video."""
    run = out / "run"
    train = TrainConfig(agent="scenerep", scenario="left_turn", steps=2000, seed=0, log_every=100,
                        checkpoint_every=5)
    agent_cfg = SACConfig(warmup_steps=500)
    resume = (run / "checkpoints" / "last").exists()
    c = make_trainer(train, agent_cfg, run, resume=resume).train()
    print(f"demo training: {c.step} steps, {c.episodes} episodes, {c.wall_s:.0f} s")
    make_policy, name, _ = load_run_policy(run, "last", "auto")
    summary = evaluate(make_policy, "left_turn", "test", episodes=5, seed=0, out_dir=out / "eval",
                       render=1, agent_name=name)
    print(format_table(summary))
    print(f"wrote {out / 'eval' / 'eval.json'}, a rendered episode in {out / 'eval' / 'videos'}, "
          f"training log in {run / 'progress.csv'}")
    print("A 2000-step demo shows the pipeline works; see the README for full 100k-step runs.")
    return 0
