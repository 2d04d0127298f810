"""Do the encoded features keep what the task needs? A linear probe per encoder option.

Images come from fresh episodes of the camera task (default sizes), flown with random
actions and restarted every ``--episode-steps`` steps so that the person appears everywhere.
Each encoder option trains its autoencoder on the first ``--train-images`` images exactly as
an agent does on its local buffer (``AgentLearner.encoder_step``, batch and step size of the
default config) for ``--updates`` updates. A ridge regression then maps the features of the
held-out images to the ground truth:

- UAV 2 (down camera): the person's ground position and UAV 1's, error in metres;
- UAV 1 (front camera): whether the person is inside the camera's horizontal field of view
  (accuracy of a linear classifier, against always guessing the majority).

The drift figure: after those updates, ``--drift-updates`` more (32: one every 32 env steps for
1,000 steps, the updated encoder's cadence), and the mean L2 move of the held-out images'
features (UAV 2's), i.e. how far what the replay stores moves under continued training.

    .venv/bin/python bench/probe_features.py --updates 300

Cities (issue 26): with ``--random-cities`` the training images come from episodes in cities drawn at random
(``--sim-random-cities``: never an evaluation city 0-999), and ``--heldout-cities 1-10`` also measures the
person's error on images of those evaluation cities (``--heldout-images`` each, their own episodes) with the
probe fitted on the training images: do the features mean the same in a city the encoder never saw?

    .venv/bin/python bench/probe_features.py --random-cities --heldout-cities 1-10 --images 2000 \
        --train-images 1000 --skip-front --options keypoints_foreground keypoints_rare

Target: person position error <= 1 m (success is within 3 m), at home and on held-out cities. Ends with one
JSON line.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from agents.config import AgentConfig  # noqa: E402
from agents.learner import AgentLearner, AgentSpec  # noqa: E402
from deploy.report.evaluation import parse_cities  # noqa: E402
from simulator import parallel_env  # noqa: E402

OPTIONS: dict[str, dict] = {
    "conv_mse (paper)": dict(encoder="conv", decoder="deconv", encoder_norm="batch", conv_channels=32,
                             reconstruction="mse"),
    "conv_upsample_foreground": dict(encoder="conv", decoder="upsample", encoder_norm="group", conv_channels=32,
                                     reconstruction="foreground"),
    "keypoints_no_mean_subtraction": dict(encoder="keypoints", encoder_norm="group", conv_channels=16,
                                          reconstruction="foreground", subtract_mean_image=False),
    "keypoints_mse": dict(encoder="keypoints", encoder_norm="group", conv_channels=16, reconstruction="mse"),
    "keypoints_foreground": dict(encoder="keypoints", encoder_norm="group", conv_channels=16,
                                 reconstruction="foreground"),
    # DrQ's random shift of the training images (4 px of 96, as DrQ's 4 of 84), mean images shifted with them.
    "keypoints_foreground_shift4": dict(encoder="keypoints", encoder_norm="group", conv_channels=16,
                                        reconstruction="foreground", augment_shift=4),
    "conv_mse_shift4 (paper + DrQ)": dict(encoder="conv", decoder="deconv", encoder_norm="batch", conv_channels=32,
                                          reconstruction="mse", augment_shift=4),
    # The features from a moving average of the encoder (SAC-AE's rate 0.05).
    "keypoints_foreground_ema": dict(encoder="keypoints", encoder_norm="group", conv_channels=16,
                                     reconstruction="foreground", encoder_ema=0.05),
    # For any city: no mean image of the training city; pixels of a colour rare in their own image weigh more.
    "keypoints_rare": dict(encoder="keypoints", encoder_norm="group", conv_channels=16, reconstruction="rare",
                           subtract_mean_image=False),
    "keypoints_rare_w200": dict(encoder="keypoints", encoder_norm="group", conv_channels=16, reconstruction="rare",
                                subtract_mean_image=False, foreground_weight=200.0),
    "keypoints_rare_minus_mean": dict(encoder="keypoints", encoder_norm="group", conv_channels=16,
                                      reconstruction="rare"),
}


def collect(n: int, episode_steps: int, seed: int, **sim: object) -> dict[str, np.ndarray]:
    """Images of both cameras and the ground truth of each step, random actions; ``sim``: SimConfig fields (the
    city: ``random_cities``, ``layout_seed``)."""
    env = parallel_env(observation="camera", **sim)
    rng = np.random.default_rng(seed)
    top, front, person, uav, in_view = [], [], [], [], []
    half_fov = math.atan(math.tan(math.radians(env.config.front_fovy_deg) / 2)
                         * env.config.front_width / env.config.front_height)
    episode = 0
    while len(top) < n:
        obs, _ = env.reset(seed=10_000_000 + seed * 100_000 + episode)
        episode += 1
        for _ in range(episode_steps):
            top.append(obs["uav2"]["image"])
            front.append(obs["uav1"]["image"])
            p, u = env.world.person_xy.copy(), env.world.uav_xy().copy()
            yaw = float(env.world.uav_state().vector()[8])
            bearing = math.atan2(p[1] - u[1], p[0] - u[0]) - yaw
            bearing = (bearing + math.pi) % (2 * math.pi) - math.pi
            person.append(p)
            uav.append(u)
            in_view.append(abs(bearing) < half_fov)
            obs, _, term, trunc, _ = env.step({"uav1": rng.uniform(-1, 1, 2).astype(np.float32)})
            if not env.agents or any(term.values()) or any(trunc.values()):
                break
    env.close()
    return {"top": np.stack(top[:n]), "front": np.stack(front[:n]), "person": np.stack(person[:n]),
            "uav": np.stack(uav[:n]), "in_view": np.array(in_view[:n], dtype=np.float64)}


def ridge(x_train: np.ndarray, y_train: np.ndarray, x_test: np.ndarray, alpha: float = 1e-2) -> np.ndarray:
    """Ridge regression with a bias, on features standardised over the training set."""
    mean, std = x_train.mean(0), x_train.std(0) + 1e-6
    a = np.c_[(x_train - mean) / std, np.ones(len(x_train))]
    b = np.c_[(x_test - mean) / std, np.ones(len(x_test))]
    w = np.linalg.solve(a.T @ a + alpha * len(a) * np.eye(a.shape[1]), a.T @ y_train)
    return b @ w


def train_encoder(images: np.ndarray, option: dict, updates: int, seed: int) -> tuple[AgentLearner, float]:
    """An agent's learner whose image buffer holds ``images``, after ``updates`` autoencoder updates."""
    config = AgentConfig(image_buffer_size=len(images), **option)
    spec = AgentSpec("probe", vector_dim=0, image_shape=tuple(images.shape[1:]), action_dim=0,
                     received_dim=0, message_dim=0, feature_dim=config.feature_dim)
    learner = AgentLearner(spec, config, seed=seed)
    for image in images:
        learner.observe_image(image)
    loss = math.nan
    for _ in range(updates):
        loss = learner.encoder_step()["ae_loss"]
    return learner, loss


def encode_all(learner: AgentLearner, images: np.ndarray) -> np.ndarray:
    return np.concatenate([learner.encode(images[i:i + 256]) for i in range(0, len(images), 256)])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--images", type=int, default=5000, help="images collected (train + test)")
    p.add_argument("--train-images", type=int, default=4000, help="of which the autoencoder and probe train on")
    p.add_argument("--updates", type=int, default=300,
                   help="autoencoder updates per option (300: the default pre-training burst)")
    p.add_argument("--drift-updates", type=int, default=32,
                   help="further updates over which the features' drift is measured (0: not measured)")
    p.add_argument("--episode-steps", type=int, default=25, help="steps per episode before a fresh start")
    p.add_argument("--options", nargs="*", default=list(OPTIONS), help="encoder options to probe")
    p.add_argument("--torch-threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--random-cities", action="store_true",
                   help="collect the training (and home test) images under --sim-random-cities: each episode in a "
                        "city drawn at random, never an evaluation city 0-999 (default: all in city 0)")
    p.add_argument("--heldout-cities", default="",
                   help="also test on these evaluation cities (layout seeds, e.g. 1-10), --heldout-images images "
                        "each, with the probe fitted on the training images: the person's error there beside the "
                        "home test's")
    p.add_argument("--heldout-images", type=int, default=200, help="images per held-out city")
    p.add_argument("--skip-front", action="store_true", help="probe UAV 2's down camera only (half the time)")
    args = p.parse_args()
    heldout = parse_cities(args.heldout_cities) if args.heldout_cities else []
    torch.set_num_threads(args.torch_threads)
    t0 = time.time()
    data = collect(args.images, args.episode_steps, args.seed, random_cities=args.random_cities)
    # Other start seeds than the training images' (seed + 1), each city's own episodes.
    away = {city: collect(args.heldout_images, args.episode_steps, args.seed + 1, layout_seed=city)
            for city in heldout}
    n = args.train_images
    print(f"collected {len(data['top'])} steps in {time.time() - t0:.0f} s; "
          f"person in UAV 1's view on {data['in_view'].mean():.0%}", flush=True)
    baseline_person = float(np.median(np.linalg.norm(data["person"][n:] - data["person"][:n].mean(0), axis=1)))
    majority = max(data["in_view"][n:].mean(), 1 - data["in_view"][n:].mean())
    results: dict[str, dict] = {}
    for name in args.options:
        option = OPTIONS[name]
        row: dict[str, Any] = {}
        t1 = time.time()
        top_learner, row["top_ae_loss"] = train_encoder(data["top"][:n], option, args.updates, args.seed)
        f = encode_all(top_learner, data["top"])
        for target in ("person", "uav"):
            pred = ridge(f[:n], data[target][:n], f[n:])
            row[f"{target}_error_m"] = float(np.median(np.linalg.norm(pred - data[target][n:], axis=1)))
        if away:
            errors = {}
            for city, images in away.items():
                pred = ridge(f[:n], data["person"][:n], encode_all(top_learner, images["top"]))
                errors[city] = np.linalg.norm(pred - images["person"], axis=1)
            row["heldout_person_error_m"] = float(np.median(np.concatenate(list(errors.values()))))
            row["heldout_person_error_m_by_city"] = {str(c): float(np.median(e)) for c, e in errors.items()}
        if args.drift_updates:
            for _ in range(args.drift_updates):
                top_learner.encoder_step()
            moved = encode_all(top_learner, data["top"][n:]) - f[n:]
            row["top_feature_drift"] = float(np.linalg.norm(moved, axis=1).mean())
        row["front_ae_loss"] = row["front_in_view_accuracy"] = math.nan
        if not args.skip_front:
            front_learner, row["front_ae_loss"] = train_encoder(data["front"][:n], option, args.updates, args.seed)
            g = encode_all(front_learner, data["front"])
            guess = ridge(g[:n], data["in_view"][:n], g[n:]) > 0.5
            row["front_in_view_accuracy"] = float((guess == (data["in_view"][n:] > 0.5)).mean())
        row["seconds"] = time.time() - t1
        results[name] = row
        away_text = f"held-out cities {row['heldout_person_error_m']:5.2f} m  " if away else ""
        print(f"{name:26s} person {row['person_error_m']:5.2f} m  {away_text}uav1 {row['uav_error_m']:5.2f} m  "
              f"front in-view acc {row['front_in_view_accuracy']:.2f}  "
              f"drift {row.get('top_feature_drift', math.nan):.3f}  "
              f"(ae loss top {row['top_ae_loss']:.5f}, front {row['front_ae_loss']:.5f}; {row['seconds']:.0f} s)",
              flush=True)
    print(f"guessing the mean: person {baseline_person:.2f} m; majority in-view accuracy {majority:.2f}")
    default = AgentConfig()
    default_name = next((k for k, v in OPTIONS.items()
                         if all(getattr(default, f) == x for f, x in v.items())), None)
    line = {"bench": "probe_features", "updates": args.updates, "drift_updates": args.drift_updates,
            "train_images": n, "random_cities": args.random_cities, "heldout_cities": heldout,
            "heldout_images_per_city": args.heldout_images if heldout else 0,
            "heldout_person_error_m": results.get(default_name, {}).get("heldout_person_error_m"),
            "test_images": len(data["top"]) - n,
            "person_error_m": results.get(default_name, {}).get("person_error_m"),
            "default_option": default_name, "mean_guess_person_error_m": baseline_person,
            "majority_in_view_accuracy": majority,
            "per_option": {k: {m: ((None if math.isnan(v) else round(v, 4)) if isinstance(v, float) else
                                   {c: round(e, 4) for c, e in v.items()}) for m, v in r.items()}
                           for k, r in results.items()}}
    print(json.dumps(line))


if __name__ == "__main__":
    main()
