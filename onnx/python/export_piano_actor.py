#!/usr/bin/env python3
"""Export a RoboPianist policy actor to the contract's ``piano_actor`` graph (issue 7).

No trained SAC actor for RoboPianist is reachable here, so this script serves two uses:

* ``export_actor(module, obs_layout, path)`` is the function a user calls on their own trained
  actor (a ``torch.nn.Module`` mapping the flattened observation ``[1, D_o]`` to the
  deterministic action ``[1, 45]`` in RoboPianist's canonical [-1, 1] space, e.g. SAC's
  ``tanh(mean)``). It writes the contract's names, static shapes and metadata, and checks the
  result against ``onnx/contract.json`` as the Rust runtime will at load.
* ``export_piano_actor.py --random --song twinkle --out FILE`` writes a random-weight MLP of that
  shape, for the daemon's tests of the imported-actor path. It plays nothing.

``awm.obs_layout`` is the observation as ``midi/python/sim_server.py`` flattens it: the keys of the
environment's observation in sorted order (``dm_env_wrappers.ConcatObservationWrapper``'s order,
which RoboPianist's own SAC training uses), each flattened row-major. The daemon refuses an actor
whose layout differs from the simulator's.

    .venv/bin/python onnx/python/export_piano_actor.py --random --song twinkle --out /tmp/actor.onnx
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np
import onnx
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from awm_models.contract import load_contract  # noqa: E402
from awm_models.onnx_export import seal, trace  # noqa: E402

ACTION_DIM = 45
SONG_ENVS = {
    "twinkle": "RoboPianist-debug-TwinkleTwinkleRousseau-v0",
    "nocturne": "RoboPianist-debug-NocturneRousseau-v0",
}


def obs_layout_of_env(song: str, obs_lookahead: int = 1) -> list[list]:
    """``[[key, size], ...]`` of the song's environment, in the (sorted) order sim_server.py flattens;
    ``obs_lookahead`` is RoboPianist's ``n_steps_lookahead`` (the goal is ``(1 + it) x 89``)."""
    os.environ.setdefault("MUJOCO_GL", "disable")
    from robopianist import suite

    env = suite.load(SONG_ENVS[song], seed=0, task_kwargs={"n_steps_lookahead": int(obs_lookahead)})
    spec = env.observation_spec()
    return [[k, int(np.prod(spec[k].shape))] for k in sorted(spec)]


class RandomActor(torch.nn.Module):
    """A two-layer MLP with tanh output: random weights, the contract's shapes."""

    def __init__(self, obs_dim: int, hidden: int = 64, seed: int = 0):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.l1 = torch.nn.Linear(obs_dim, hidden)
        self.l2 = torch.nn.Linear(hidden, ACTION_DIM)
        with torch.no_grad():
            for p in self.parameters():
                p.copy_(torch.randn(p.shape, generator=g) * 0.1)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.l2(torch.relu(self.l1(observation))))


def export_actor(module: torch.nn.Module, obs_layout: list, path: Path, trained: bool,
                 model_config: str = "imported") -> onnx.ModelProto:
    contract = load_contract()
    d_o = int(sum(n for _, n in obs_layout))
    dims = {"D_o": d_o, "A_p": ACTION_DIM}
    model = trace(module.eval(), (torch.zeros(1, d_o),), "piano_actor", contract)
    meta = {
        "awm.contract_version": str(contract["contract_version"]),
        "awm.graph": "piano_actor",
        "awm.model_config": model_config,
        "awm.trained": "true" if trained else "false",
        "awm.dims": json.dumps(dims, sort_keys=True),
        "awm.obs_layout": json.dumps(obs_layout),
        "awm.action_space": "canonical_[-1,1]",
    }
    seal(model, "piano_actor", dims, meta, "awm onnx/python/export_piano_actor.py", contract)
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(model, str(path))
    return model


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--random", action="store_true", required=True,
                    help="export a random-weight MLP (a trained actor goes through export_actor())")
    ap.add_argument("--song", choices=sorted(SONG_ENVS), default="twinkle")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--obs-lookahead", type=int, default=1,
                    help="future goal rows in the observation (n_steps_lookahead; default 1)")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    layout = obs_layout_of_env(args.song, args.obs_lookahead)
    d_o = sum(n for _, n in layout)
    export_actor(RandomActor(d_o, seed=args.seed), layout, args.out, trained=False,
                 model_config="random")
    print(json.dumps({"out": str(args.out), "D_o": d_o, "A_p": ACTION_DIM, "obs_layout": layout}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
