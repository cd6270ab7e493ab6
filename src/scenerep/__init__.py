"""Scene-Rep Transformer: scene representation learning for RL decision-making in urban driving."""

__version__ = "0.1.0"

from scenerep.envs import register_envs as _register_envs  # noqa: E402

_register_envs()


def load_policy(run, which: str = "best", device: str = "auto"):
    """A trained run folder as a policy with `act(obs)` (see `scenerep.runs.load_policy`)."""
    from scenerep.runs import load_policy as _load_policy

    return _load_policy(run, which, device)
