"""The MST encoder's forward + backward at a git revision against the working tree, timed
interleaved in one process (so both see the same load): how an encoder change of issue 18
was measured.

    python scripts/ab_encoder.py HEAD~1 --rows 32 96

Both encoders get the same weights and the same random scenes; the script prints the
largest differences of the latent and of the gradients, then medians and the ratio.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
import types

import numpy as np
import torch

import scenerep.models.mst as current
from scenerep.bench.learner import random_scene
from scenerep.scene.spaces import StateConfig


def module_at(revision: str) -> types.ModuleType:
    """`scenerep.models.mst` as it was at `revision` (its imports resolve to today's package)."""
    source = subprocess.run(["git", "show", f"{revision}:src/scenerep/models/mst.py"], capture_output=True,
                            text=True, check=True).stdout
    module = types.ModuleType(f"mst_at_{revision}")
    exec(compile(source, f"mst.py@{revision}", "exec"), module.__dict__)
    return module


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("revision", help="git revision of the 'before' encoder (e.g. HEAD~1)")
    p.add_argument("--rows", type=int, nargs="+", default=[32, 96], help="batch rows (scenes) per pass")
    p.add_argument("--iters", type=int, default=40)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    state_cfg = StateConfig()
    torch.manual_seed(0)
    before = module_at(args.revision).MultiStageTransformer(state_cfg)
    after = current.MultiStageTransformer(state_cfg)
    after.load_state_dict(before.state_dict())
    rng = np.random.default_rng(0)
    for rows in args.rows:
        obs = {k: torch.as_tensor(v) for k, v in random_scene(rng, state_cfg, (rows,)).items()}

        def step(model: torch.nn.Module) -> tuple[float, torch.Tensor, tuple[torch.Tensor, ...]]:
            t0 = time.perf_counter()
            h = model(obs)
            grads = torch.autograd.grad(h.square().sum(), list(model.parameters()))
            return time.perf_counter() - t0, h, grads

        t_before, t_after = [], []
        for i in range(args.iters + 5):
            tb, hb, gb = step(before)
            ta, ha, ga = step(after)
            if i >= 5:
                t_before.append(tb)
                t_after.append(ta)
        dh = (hb - ha).abs().max().item()
        dg = max((x - y).abs().max().item() for x, y in zip(gb, ga))
        mb, ma = statistics.median(t_before) * 1e3, statistics.median(t_after) * 1e3
        print(f"rows {rows}: {args.revision} {mb:.2f} ms, working tree {ma:.2f} ms, {mb / ma:.2f}x "
              f"(max |dh| {dh:.1e}, max |dgrad| {dg:.1e})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
