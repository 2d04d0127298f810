"""How a team's sizes scale with its shape: K seekers and M observers (``--sim-seekers``, ``--sim-observers``).

For each team shape of the camera task at the default preset's settings, from the builders every role uses
(``deploy.build.roles``; nothing is trained, nothing is measured on the bus):

- the listener's input: each agent hears every other agent's message, (N - 1) x message size, N = K + M;
- the critic's input: every agent's observation and extended action;
- the replay: bytes per stored frame, and the memory of the preset's capacity (the figure ``check_fits`` checks
  against the machine before allocating);
- the update traffic of the default (actors trained at the critic): each agent's observation and action to the
  critic every step, and each agent's actor weights every ``actor_sync_every`` transitions in the wire dtype,
  payload bytes per env step (message headers left out: about 120 B per message). The weights go as a whole
  (a key sending) every ``actor_sync_key_every``-th sending and as a lossless delta from the last one otherwise
  (``protocol.weights_delta``), whose size depends on how much training moved them: the bench gives the bounds,
  every sending whole (``actor_weights_whole_bytes_per_step``) and the key sendings alone
  (``actor_weights_key_bytes_per_step``); ``bench/bandwidth.py`` measures the real figure.

    python bench/team_sizes.py                  # K + M = 2, 3, 4, 6
    python bench/team_sizes.py --shapes 1x1 4x4

Prints a table and, last, one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

from deploy.build import roles  # noqa: E402
from deploy.build.env_adapter import describe_agent  # noqa: E402
from deploy.build.learn_config import preset  # noqa: E402
from simulator.config import SimConfig  # noqa: E402
from simulator.env import UrbanSearchEnv  # noqa: E402

SHAPES = ((1, 1), (2, 1), (1, 2), (2, 2), (3, 3), (2, 4))
"""K + M = 2, 3, 3, 4, 6, 6."""


def team_sizes(seekers: int, observers: int, preset_name: str = "default") -> dict:
    config = preset(preset_name)
    env = UrbanSearchEnv(SimConfig(seekers=seekers, observers=observers))
    try:
        names = list(env.possible_agents)
        layouts = []
        for name in names:
            io = describe_agent(name, env.observation_space(name), env.action_space(name))
            layouts.append(roles.agent_layout(config, names, name, io.vector_dim, io.image_shape, io.action_dim))
    finally:
        env.close()
    segments, _ = roles.replay_layout(config, layouts)
    frame = sum(d * np.dtype(t).itemsize for segs in segments for d, t in segs) + 4 * sum(
        layout.ext_action_dim for layout in layouts) + 14  # as deploy.build.roles.make_critic sizes it
    copies = roles.actor_copies(config, names, layouts)
    wire = np.dtype(config.update_wire_dtype).itemsize
    weights = sum(copy.actor_weights_size() for copy in copies)
    observations = sum(sum(d * np.dtype(t).itemsize for d, t in segs) + 4 * layout.ext_action_dim
                       for segs, layout in zip(segments, layouts, strict=True))
    return {
        "seekers": seekers, "observers": observers, "agents": len(names),
        "message_size": config.agent.message_size,
        "listener_received_dim": [layout.received_dim for layout in layouts],
        "agent_obs_dims": [layout.obs_dim for layout in layouts],
        "critic_input_dim": sum(layout.obs_dim + layout.ext_action_dim for layout in layouts),
        "replay_frame_bytes": frame,
        "replay_capacity": config.critic.replay_capacity,
        "replay_mb": round(frame * config.critic.replay_capacity / 1e6, 1),
        "actor_weights_values": weights,
        "observation_bytes_per_step": observations,
        "actor_weights_whole_bytes_per_step": round(weights * wire / config.actor_sync_every, 1),
        "actor_weights_key_bytes_per_step": round(
            weights * wire / (config.actor_sync_every * max(1, config.actor_sync_key_every)), 1),
        "messages_bytes_per_step": len(names) * config.agent.message_size * 4,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--shapes", nargs="*", default=[f"{k}x{m}" for k, m in SHAPES],
                        help="team shapes as KxM (seekers x observers)")
    parser.add_argument("--preset", default="default")
    args = parser.parse_args(argv)
    rows = [team_sizes(*(int(v) for v in shape.split("x")), args.preset) for shape in args.shapes]
    print("| K | M | N | heard (N-1) x message | critic input | replay frame B | replay MB | "
          "to the critic B/step | actor weights B/step (keys .. all whole) | messages B/step |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['seekers']} | {r['observers']} | {r['agents']} | {r['listener_received_dim'][0]} | "
              f"{r['critic_input_dim']} | {r['replay_frame_bytes']} | {r['replay_mb']} | "
              f"{r['observation_bytes_per_step']} | {r['actor_weights_key_bytes_per_step']} .. "
              f"{r['actor_weights_whole_bytes_per_step']} | "
              f"{r['messages_bytes_per_step']} |")
    print(json.dumps({"bench": "team_sizes", "preset": args.preset, "shapes": rows}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
