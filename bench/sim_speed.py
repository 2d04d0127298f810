"""Env steps per second vs the bare MuJoCo floor, on one core; and with a fixed city vs random cities.

The floor is what a step cannot avoid: the same 6 `mj_step` calls and the same
two camera renders (front at the front size, top at the top size) on the same
model, with no env logic (no PID, no contacts, no stacking, no reward). It
replays the env's own trajectory (the recorded wrenches and resets), because
render time depends on what the cameras see. Env and floor run in alternating
blocks so that load from other jobs hits both alike; figures are block medians.

Random cities (``--sim-random-cities``): the default preset's env with a fixed city and with a city drawn
and repainted at every reset, in alternating blocks of one short episode each (``--city-episode-steps``
steps of random actions after a reset with a training episode's seed, so every block of the random env is
another city). Steps/s are totals over the blocks, resets included; the ratio is random over fixed. Short
episodes are the hard case: the repainting is paid once per episode.

Usage: .venv/bin/python bench/sim_speed.py [--blocks 40] [--steps 25] [--city-blocks 60]
       [--city-episode-steps 30] [--out bench/results]
Ends with one line of JSON.
"""

from __future__ import annotations

import os

# One core: BLAS/OpenMP threads and Mesa llvmpipe's raster threads off, and the
# process pinned to a single CPU (before numpy and mujoco are imported).
for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[var] = "1"
os.environ["LP_NUM_THREADS"] = "0"
os.environ.setdefault("MUJOCO_GL", "egl")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from simulator import parallel_env  # noqa: E402
from simulator.config import drawn_city  # noqa: E402
from simulator.scene import FRONT_CAMERA, TOP_CAMERA  # noqa: E402

# CPU time of this process, not wall time: the machine is shared, and a block
# that loses the core to another job must not count that wait. With the process
# pinned to one core and llvmpipe rendering in the calling thread, CPU time is
# the work done. `--clock wall` measures wall time instead.
CLOCK = time.process_time

try:
    import torch  # noqa: E402

    torch.set_num_threads(1)
except ImportError:  # the bench does not need torch; limit it only if present
    pass


def _env_block(env, steps: int, rng: np.random.Generator) -> float:
    """Env steps/s over `steps` steps of random actions, resets included."""
    start = CLOCK()
    for _ in range(steps):
        if not env.agents:
            env.reset()
        action = rng.uniform(-1, 1, size=2).astype(np.float32)
        env.step({"uav1": action, "uav2": np.zeros(0, np.float32)})
    return steps / (CLOCK() - start)


class TrajectoryLog:
    """Records what the env did to MuJoCo: each physics step's wrench and each reset.

    Rendering cost depends on what the cameras see, so the floor must replay
    the env's own trajectory rather than render a parked UAV.
    """

    def __init__(self, world) -> None:
        self.world = world
        self.events: list = []
        reset = world.reset
        log = self

        class RecordingController:
            def __init__(self, inner) -> None:
                self.inner = inner

            def __call__(self, *args):
                force, moment = self.inner(*args)
                log.events.append(np.array(force + moment))
                return force, moment

            def reset(self) -> None:
                self.inner.reset()

        def recording_reset(*args):
            reset(*args)
            self.events.append(self.snapshot())

        world.controller = RecordingController(world.controller)
        world.reset = recording_reset

    def snapshot(self) -> tuple[np.ndarray, ...]:
        d = self.world.data
        return (d.qpos.copy(), d.qvel.copy(), d.mocap_pos.copy(), d.mocap_quat.copy())

    def take(self) -> list:
        events, self.events = self.events, []
        return events


class Floor:
    """The env's physics steps (same wrenches, so the same trajectory) and renders, nothing else."""

    def __init__(self, env) -> None:
        cfg = env.config
        self.model = env.world.model
        self.data = mujoco.MjData(self.model)
        self.body = self.model.body("uav1").id
        self.substeps = cfg.physics_steps_per_decision
        self.cameras = [
            (mujoco.Renderer(self.model, cfg.front_height, cfg.front_width), FRONT_CAMERA),
            (mujoco.Renderer(self.model, cfg.top_height, cfg.top_width), TOP_CAMERA),
        ]

    def _teleport(self, snapshot) -> None:
        qpos, qvel, mocap_pos, mocap_quat = snapshot
        self.data.qpos[:], self.data.qvel[:] = qpos, qvel
        self.data.mocap_pos[:], self.data.mocap_quat[:] = mocap_pos, mocap_quat

    def replay(self, start, events: list) -> float:
        """Steps/s replaying `events` from the state `start`: mj_step x substeps + renders."""
        self._teleport(start)
        mujoco.mj_forward(self.model, self.data)
        wrench = self.data.xfrc_applied[self.body]
        steps, substep = 0, 0
        begin = CLOCK()
        for event in events:
            if isinstance(event, tuple):  # an env reset: the floor jumps there too
                self._teleport(event)
                continue
            wrench[:] = event
            mujoco.mj_step(self.model, self.data)
            substep += 1
            if substep == self.substeps:
                substep = 0
                steps += 1
                for renderer, camera in self.cameras:
                    renderer.update_scene(self.data, camera=camera)
                    renderer.render()
        return steps / (CLOCK() - begin)

    def close(self) -> None:
        for renderer, _ in self.cameras:
            renderer.close()


def measure(preset: str, blocks: int, steps: int) -> dict[str, float]:
    env = parallel_env(preset=preset)
    log = TrajectoryLog(env.world)
    env.reset(seed=0)
    floor = Floor(env)
    rng = np.random.default_rng(0)
    _env_block(env, 10, rng)  # warm-up: GL contexts, caches
    floor.replay(log.snapshot(), log.take())
    env_rates, floor_rates = [], []
    for _ in range(blocks):
        start = log.snapshot()
        env_rates.append(_env_block(env, steps, rng))
        floor_rates.append(floor.replay(start, log.take()))
    floor.close()
    env.close()
    # Short alternating blocks spread other jobs' load over both; the ratio of
    # the median block rates is robust to a block that caught a burst.
    env_sps, floor_sps = statistics.median(env_rates), statistics.median(floor_rates)
    cfg = env.config
    return {
        "front_hw": f"{cfg.front_height}x{cfg.front_width}",
        "top_hw": f"{cfg.top_height}x{cfg.top_width}",
        "steps_per_s": round(env_sps, 1),
        "floor_steps_per_s": round(floor_sps, 1),
        "ratio_to_floor": round(env_sps / floor_sps, 3),
    }


def measure_cities(blocks: int, episode_steps: int, count: int) -> dict[str, float]:
    """Env steps/s with a fixed city, with random cities, and with those cities each compiled once."""
    cities = [drawn_city(2 * k) for k in range(count)]  # the random env's cities: block b resets with seed 2(b % n)
    envs = {"fixed": parallel_env(), "random": parallel_env(random_cities=True)}
    compiled = {city: parallel_env(layout_seed=city) for city in cities}
    for env in [*envs.values(), *compiled.values()]:
        env.reset(seed=0)
        _env_block(env, 10, np.random.default_rng(0))  # warm-up: GL contexts, caches
    names = ("fixed", "random", "compiled")
    steps = dict.fromkeys(names, 0)
    seconds = dict.fromkeys(names, 0.0)
    resets: dict[str, list[float]] = {name: [] for name in names}
    for block in range(blocks):
        seed = 2 * (block % count)  # a training episode's seed: the random env repaints city 1000 + seed
        runs = [("fixed", envs["fixed"]), ("random", envs["random"]), ("compiled", compiled[drawn_city(seed)])]
        for name, env in runs[block % 3:] + runs[:block % 3]:  # none always runs first
            rng = np.random.default_rng(block)  # the same actions for all
            start = CLOCK()
            env.reset(seed=seed)
            resets[name].append(CLOCK() - start)
            n = 0
            while n < episode_steps and env.agents:
                action = rng.uniform(-1, 1, size=2).astype(np.float32)
                env.step({"uav1": action, "uav2": np.zeros(0, np.float32)})
                n += 1
            steps[name] += n
            seconds[name] += CLOCK() - start
    world = envs["random"].world
    repaint = []
    for k in range(200):  # the repainting alone: draw the city, write it into the model
        start = CLOCK()
        world.set_city(drawn_city(2 * k + 1))
        repaint.append(CLOCK() - start)
    for env in [*envs.values(), *compiled.values()]:
        env.close()
    rate = {name: steps[name] / seconds[name] for name in names}
    return {
        "blocks": blocks,
        "episode_steps": episode_steps,
        "cities": cities,
        "fixed_city_steps_per_s": round(rate["fixed"], 1),
        "random_cities_steps_per_s": round(rate["random"], 1),
        "same_cities_compiled_steps_per_s": round(rate["compiled"], 1),
        "random_cities_ratio": round(rate["random"] / rate["fixed"], 3),
        "repainting_ratio": round(rate["random"] / rate["compiled"], 3),
        "fixed_city_reset_ms": round(1e3 * statistics.median(resets["fixed"]), 2),
        "random_cities_reset_ms": round(1e3 * statistics.median(resets["random"]), 2),
        "same_cities_compiled_reset_ms": round(1e3 * statistics.median(resets["compiled"]), 2),
        "set_city_ms": round(1e3 * statistics.median(repaint), 2),
        "mean_episode_steps": {name: round(steps[name] / blocks, 1) for name in names},
    }


def measure_ground_truth(steps: int) -> float:
    env = parallel_env(observation="ground_truth")
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    _env_block(env, 50, rng)
    rate = statistics.median(_env_block(env, steps, rng) for _ in range(3))
    env.close()
    return round(rate, 1)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--blocks", type=int, default=40, help="alternating blocks per preset")
    parser.add_argument("--steps", type=int, default=25, help="steps per block")
    parser.add_argument("--city-blocks", type=int, default=120,
                        help="alternating one-episode blocks per env of the fixed vs random cities comparison")
    parser.add_argument("--city-count", type=int, default=12,
                        help="how many cities the random env cycles through (each also compiled once)")
    parser.add_argument("--city-episode-steps", type=int, default=30,
                        help="steps of each episode of that comparison (fewer if it ends sooner)")
    parser.add_argument("--cpu", type=int, default=None, help="CPU to pin to (default: the last)")
    parser.add_argument("--out", type=Path, default=None,
                        help="folder for sim_speed.json and sim_speed.md (sim_speed_wall.* with --clock wall)")
    parser.add_argument("--clock", choices=("cpu", "wall"), default="cpu",
                        help="time source: process CPU time (robust on a shared machine) or wall")
    args = parser.parse_args()
    global CLOCK
    CLOCK = time.process_time if args.clock == "cpu" else time.perf_counter
    cpu = args.cpu if args.cpu is not None else max(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpu})

    results = {preset: measure(preset, args.blocks, args.steps) for preset in ("default", "paper")}
    cities = measure_cities(args.city_blocks, args.city_episode_steps, args.city_count)
    gt_sps = measure_ground_truth(1000)
    summary = {
        "bench": "sim_speed",
        "steps_per_s": results["default"]["steps_per_s"],
        "ratio_to_floor": results["default"]["ratio_to_floor"],
        "default_steps_per_s": results["default"]["steps_per_s"],
        "default_floor_steps_per_s": results["default"]["floor_steps_per_s"],
        "default_ratio_to_floor": results["default"]["ratio_to_floor"],
        "paper_steps_per_s": results["paper"]["steps_per_s"],
        "paper_floor_steps_per_s": results["paper"]["floor_steps_per_s"],
        "paper_ratio_to_floor": results["paper"]["ratio_to_floor"],
        "ground_truth_steps_per_s": gt_sps,
        "fixed_city_steps_per_s": cities["fixed_city_steps_per_s"],
        "random_cities_steps_per_s": cities["random_cities_steps_per_s"],
        "random_cities_ratio": cities["random_cities_ratio"],
        "same_cities_compiled_steps_per_s": cities["same_cities_compiled_steps_per_s"],
        "repainting_ratio": cities["repainting_ratio"],
        "set_city_ms": cities["set_city_ms"],
        "cpus_used": 1,
        "clock": args.clock,
    }
    for preset, r in results.items():
        print(f"{preset:8s} front {r['front_hw']:>7s} top {r['top_hw']:>7s}: "
              f"{r['steps_per_s']:7.1f} env steps/s, floor {r['floor_steps_per_s']:7.1f}, "
              f"ratio {r['ratio_to_floor']:.3f}")
    print(f"ground_truth (no rendering): {gt_sps:.1f} env steps/s")
    c = cities
    print(f"default preset, {c['episode_steps']}-step episodes: fixed city {c['fixed_city_steps_per_s']:.1f} env "
          f"steps/s, random cities {c['random_cities_steps_per_s']:.1f} (ratio {c['random_cities_ratio']:.3f}), "
          f"the same {len(c['cities'])} cities compiled once each {c['same_cities_compiled_steps_per_s']:.1f} "
          f"(ratio {c['repainting_ratio']:.3f}); repainting {c['set_city_ms']:.2f} ms per episode")
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        command = "python " + " ".join(["bench/sim_speed.py", *sys.argv[1:]])
        record = {**summary, "presets": results, "random_cities": cities, "command": command,
                  "mujoco": mujoco.__version__, "machine": platform.machine(),
                  "cpu_count": os.cpu_count(), "loadavg_1min": round(os.getloadavg()[0], 2),
                  "date_utc": time.strftime("%Y-%m-%dT%H:%MZ",
                                                                         time.gmtime())}
        suffix = "" if args.clock == "cpu" else f"_{args.clock}"
        (args.out / f"sim_speed{suffix}.json").write_text(json.dumps(record, indent=2) + "\n")
        lines = [
            "# sim_speed", "",
            f"Command: `MUJOCO_GL=egl .venv/bin/{command}` ({record['date_utc']}, "
            f"MuJoCo {record['mujoco']}, pinned to 1 of {record['cpu_count']} CPUs, "
            f"llvmpipe single-threaded, {args.clock} clock, shared machine).", "",
            "| preset | front HxW | top HxW | env steps/s | floor steps/s | ratio |",
            "|---|---|---|---|---|---|",
        ]
        lines += [f"| {p} | {r['front_hw']} | {r['top_hw']} | {r['steps_per_s']} | "
                  f"{r['floor_steps_per_s']} | {r['ratio_to_floor']} |" for p, r in results.items()]
        c = cities
        lines += ["", f"Ground-truth observations (no rendering): {gt_sps} env steps/s.", "",
                  "Targets: ratio to floor >= 0.9; >= 30 env steps/s at the paper preset on one "
                  f"core. Load average (1 min) at the end: {record['loadavg_1min']} on "
                  f"{record['cpu_count']} CPUs (other jobs were running).", "",
                  "Floor: the same 6 mj_step calls and the same two camera renders per step on "
                  "the same model, replaying the env's trajectory (recorded wrenches and resets), "
                  "without env logic. Medians of alternating blocks; random actions.", "",
                  "## Fixed city vs random cities (`--sim-random-cities`)", "",
                  f"Default preset, cameras. Blocks of one episode each: a reset with a training episode's seed, "
                  f"then up to {c['episode_steps']} steps of random actions, the three envs in turn ({c['blocks']} "
                  f"blocks each). The random env repaints its model at every reset and cycles through "
                  f"{len(c['cities'])} cities ({c['cities'][0]}, {c['cities'][1]}, ..., {c['cities'][-1]}); the third "
                  "env is one env per city of those, each compiled once with that city's layout (in the fixed "
                  "city's light), so it shows the same buildings without repainting anything. Totals over the "
                  "blocks, resets included.", "",
                  "| env | env steps/s | reset ms (median) | steps per episode |", "|---|---|---|---|",
                  *[f"| {label} | {c[key + '_steps_per_s']} | {c[key + '_reset_ms']} | "
                    f"{c['mean_episode_steps'][name]} |"
                    for label, key, name in (("fixed city (`layout_seed` 0)", "fixed_city", "fixed"),
                                             ("random cities, repainted at each reset", "random_cities", "random"),
                                             ("the same cities, compiled once each", "same_cities_compiled",
                                              "compiled"))],
                  "",
                  f"Random cities / fixed city: {c['random_cities_ratio']}; random cities / the same cities compiled: "
                  f"{c['repainting_ratio']} (the cost of repainting; target >= 0.9 for both). Drawing and "
                  f"repainting one city (`World.set_city`) alone: {c['set_city_ms']} ms (median of 200). The first "
                  "ratio also holds what the cities show: another city's buildings take another time to render "
                  "than city 0's.", ""]
        (args.out / f"sim_speed{suffix}.md").write_text("\n".join(lines))
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
