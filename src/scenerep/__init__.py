"""Scene-Rep Transformer: scene representation learning for RL decision-making in urban driving."""

__version__ = "0.1.0"

from scenerep.envs import register_envs as _register_envs  # noqa: E402

_register_envs()
