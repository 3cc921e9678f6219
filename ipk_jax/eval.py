"""Play a trained policy back: deterministic episodes on the run's env, returns and task lengths
printed and written to a CSV, and optionally an MP4.

  python -m ipk_jax.eval RUN_DIR [--episodes N] [--policy fused|actor] [--video FILE.mp4]
                         [--camera tip|side|both] [--max-steps N] [--seed S] [--csv FILE]

The policy is the run's latest intact checkpoint (`ipk_jax.load`); a basic run plays its
calibrated prior. On the simulator the video shows the tip camera (what the controller sees) and
the side view side by side, the target ringed in each, with the step, its reward and the return so
far written on the frame; a gymnasium run's video is the env's own rendering (`render_mode=
"rgb_array"`, which some envs need extra packages for). Bad arguments stop with one line on stderr
(exit status 2) before anything is written.
"""

from __future__ import annotations

import argparse
import os
import pathlib

import numpy as np

CAMERAS = ("tip", "side", "both")
VIDEO_SCALE = 2 / 3  # each 960x720 view is written at 640x480 (a 1280x480 frame for "both")
RING = (0, 255, 0)  # RGB colour of the target's ring
TEXT = (255, 255, 255)


def parse_args(argv: list[str] | None):
    p = argparse.ArgumentParser(
        prog="python -m ipk_jax.eval", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("run_dir", type=pathlib.Path, help="a run directory of `python -m ipk_jax.train sim|gym`")
    p.add_argument("--episodes", type=int, default=3, help="deterministic episodes (default 3)")
    p.add_argument(
        "--policy", default="fused", help="fused (the run's evaluated policy) or actor (IPK: the actor alone)"
    )
    p.add_argument("--video", type=pathlib.Path, default=None, help="record the episodes to this .mp4")
    p.add_argument("--camera", default=None, help="simulator video: tip, side or both (default both)")
    p.add_argument("--max-steps", type=int, default=None, help="cut each episode after this many steps")
    p.add_argument("--seed", type=int, default=0, help="seed of the episodes' start states")
    p.add_argument("--csv", type=pathlib.Path, default=None, help="default: RUN_DIR/eval-<policy>.csv")
    return p.parse_args(argv)


def check_args(args, command_name: str) -> None:
    """ValueError naming the argument and what is allowed."""
    from ipk_jax.api import POLICIES

    if args.episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
    if args.max_steps is not None and args.max_steps < 1:
        raise ValueError(f"--max-steps must be >= 1, got {args.max_steps}")
    if args.policy not in POLICIES:
        raise ValueError(f"--policy must be one of {list(POLICIES)}, got {args.policy!r}")
    if args.camera is not None and args.camera not in CAMERAS:
        raise ValueError(f"--camera must be one of {list(CAMERAS)}, got {args.camera!r}")
    if args.camera is not None and command_name != "sim":
        raise ValueError(f"--camera is for simulator runs; a `{command_name}` run's video is the env's own rendering")
    if args.video is not None and args.video.suffix.lower() != ".mp4":
        raise ValueError(f"--video must name an .mp4 file, got {str(args.video)!r}")


# ------------------------------------------------------------------------------------ frames
def put_text(img: np.ndarray, text: str, org: tuple[int, int], scale: float = 0.6) -> None:
    """Text drawn once on a dark box behind it, readable on any background (in place). (An
    outline drawn as a thicker copy of the text read as a second, offset copy at video sizes.)"""
    import cv2

    font = cv2.FONT_HERSHEY_SIMPLEX
    (w, h), baseline = cv2.getTextSize(text, font, scale, 1)
    x, y = org
    cv2.rectangle(
        img,
        (max(x - 4, 0), max(y - h - 4, 0)),
        (min(x + w + 4, img.shape[1] - 1), min(y + baseline + 2, img.shape[0] - 1)),
        (0, 0, 0),
        cv2.FILLED,
    )
    cv2.putText(img, text, org, font, scale, TEXT, 1, cv2.LINE_AA)


def ring(img: np.ndarray, xy, radius: int = 18) -> None:
    """Ring the target at pixel `xy` (x right, y down), if it is inside the image (in place)."""
    import cv2

    x, y = float(xy[0]), float(xy[1])
    if np.isfinite(x) and np.isfinite(y) and 0 <= x < img.shape[1] and 0 <= y < img.shape[0]:
        cv2.circle(img, (int(round(x)), int(round(y))), radius, RING, 2, cv2.LINE_AA)


def compose(views: list[np.ndarray], labels: list[str], caption: str) -> np.ndarray:
    """The views (RGB) scaled by VIDEO_SCALE and side by side, each labelled, the caption on top."""
    import cv2

    scaled = []
    for view, label in zip(views, labels):
        h, w = view.shape[:2]
        small = cv2.resize(view, (round(w * VIDEO_SCALE), round(h * VIDEO_SCALE)), interpolation=cv2.INTER_AREA)
        put_text(small, label, (10, small.shape[0] - 12))
        scaled.append(small)
    frame = np.ascontiguousarray(np.concatenate(scaled, axis=1))
    put_text(frame, caption, (10, 24))
    return frame


class SimFrames:
    """Frames of the simulator: the tip camera and/or the side view of an `EnvState`, the target
    ringed where each camera sees it (the tip camera's ring is the observation's w, l)."""

    def __init__(self, env, camera: str):
        from ipk_jax.envs.gym_env import _SceneRenderer
        from ipk_jax.robot.camera import ensure_offscreen_gl

        ensure_offscreen_gl()
        self.env, self.camera = env, camera
        names = ("tip", "side") if camera == "both" else (camera,)
        self.scenes = {name: _SceneRenderer(env, name) for name in names}

    def target_pixel(self, name: str, scene, state) -> tuple[float, float]:
        cam = self.env.config.camera
        if name == "tip":  # the observation is the target's offset from the centre, pixel_scale units a pixel
            w, l = np.asarray(state.obs[:2]) / cam.pixel_scale
            return cam.width / 2 + w, cam.height / 2 + l
        import dataclasses

        from ipk_jax.envs.camera import project

        model, data, cam_id = scene._model, scene._data, scene._camera  # as render() left them
        side = dataclasses.replace(cam, fovy_deg=float(model.cam_fovy[cam_id]), pixel_scale=1.0)
        target = np.asarray(state.route[int(state.waypoint)])
        w, l, _, visible = project(side, data.cam_xpos[cam_id], data.cam_xmat[cam_id].reshape(3, 3), target)
        return (cam.width / 2 + float(w), cam.height / 2 + float(l)) if bool(visible) else (np.nan, np.nan)

    def __call__(self, state, caption: str) -> np.ndarray:
        views, labels = [], []
        for name, scene in self.scenes.items():
            view = np.ascontiguousarray(scene.render(state.data))
            ring(view, self.target_pixel(name, scene, state))
            views.append(view)
            labels.append({"tip": "tip camera", "side": "side view"}[name])
        return compose(views, labels, caption)

    def close(self):
        for scene in self.scenes.values():
            scene.close()


class VideoFile:
    """An MP4 written frame by frame with OpenCV (RGB frames of one size)."""

    def __init__(self, path: pathlib.Path, fps: float):
        self.path, self.fps, self.writer = pathlib.Path(path), fps, None

    def write(self, rgb: np.ndarray) -> None:
        import cv2

        if self.writer is None:  # opened on the first frame, whose size fixes the video's
            self.path.parent.mkdir(parents=True, exist_ok=True)
            h, w = rgb.shape[:2]
            self.writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"mp4v"), self.fps, (w, h))
            if not self.writer.isOpened():
                raise RuntimeError(f"OpenCV cannot write {self.path} (mp4v codec)")
        self.writer.write(np.ascontiguousarray(rgb[..., ::-1]))  # OpenCV writes BGR

    def close(self) -> None:
        if self.writer is not None:
            self.writer.release()
            self.writer = None


# ---------------------------------------------------------------------------------- episodes
def sim_episodes(policy, env, episodes: int, seed: int, max_steps: int | None, frames=None, video=None) -> list[dict]:
    """Deterministic episodes of `policy` (an `ipk_jax.api.Policy` of a sim run) on `env`."""
    import dataclasses

    import jax

    from ipk_jax.loops.host import EnvRunner

    runner = EnvRunner(env, lambda obs, key: policy.act_jax(obs[None], key)[0], jit=False)
    rows, keys = [], jax.random.split(jax.random.key(seed), episodes)
    for i in range(episodes):
        progress = {"t": 0, "ret": 0.0}

        def watch(state, reward):
            progress["t"] += 1
            progress["ret"] += reward
            if video is not None:
                caption = (
                    f"{policy.label}  episode {i + 1}/{episodes}  step {progress['t']}  "
                    f"reward {reward:+.2f}  return {progress['ret']:.1f}"
                )
                video.write(frames(state, caption))

        stats = runner.episode(keys[i], i, watch=watch, max_steps=max_steps)
        rows.append({k: v for k, v in dataclasses.asdict(stats).items()})
    return rows


def gym_episodes(policy, episodes: int, seed: int, max_steps: int | None, video=None) -> list[dict]:
    """Deterministic episodes of a gym run's policy on a fresh copy of its env (reset seeds seed+i)."""
    import gymnasium

    from ipk_jax.loops.host import gym_episode, register_own_ids

    register_own_ids(policy.config.env)
    env = gymnasium.make(policy.config.env, render_mode="rgb_array" if video is not None else None)
    rows = []
    try:
        for i in range(episodes):

            def record(step, reward, total, i=i):
                frame = np.ascontiguousarray(env.render())
                put_text(
                    frame,
                    f"episode {i + 1}/{episodes}  step {step}  reward {reward:+.2f}  return {total:.1f}",
                    (10, 24),
                    scale=0.5,
                )
                video.write(frame)

            total, steps, outcome = gym_episode(
                env, lambda obs, _: policy(obs), seed + i, max_steps, record if video is not None else None
            )
            rows.append({"episode": i, "episode_return": total, "task_length": steps, "outcome": outcome})
    finally:
        env.close()
    return rows


def check_gym_render(env_id: str) -> None:
    """A gym env that cannot render refuses --video before anything is written."""
    import gymnasium

    from ipk_jax.loops.host import register_own_ids

    register_own_ids(env_id)
    try:
        env = gymnasium.make(env_id, render_mode="rgb_array")
        env.reset(seed=0)
        frame = env.render()
        env.close()
    except Exception as err:  # noqa: BLE001  missing renderer packages fail in many ways
        raise ValueError(f"--video: {env_id} cannot render rgb_array frames ({type(err).__name__}: {err})") from None
    if frame is None:
        raise ValueError(f"--video: {env_id} renders no rgb_array frames")


def evaluate(
    run_dir,
    episodes: int = 3,
    policy: str = "fused",
    video=None,
    camera: str | None = None,
    max_steps: int | None = None,
    seed: int = 0,
    csv=None,
) -> list[dict]:
    """What the command does, callable from Python; returns the episodes' rows."""
    return run(
        argparse.Namespace(
            run_dir=pathlib.Path(run_dir),
            episodes=episodes,
            policy=policy,
            video=None if video is None else pathlib.Path(video),
            camera=camera,
            max_steps=max_steps,
            seed=seed,
            csv=None if csv is None else pathlib.Path(csv),
        )
    )


def run(args) -> list[dict]:
    from ipk_jax import api
    from ipk_jax.records import atomic_write_text, rows_to_csv

    name, _ = api.saved(args.run_dir)
    check_args(args, name)
    pol = api.load(args.run_dir, policy=args.policy)
    video = None
    if args.video is not None:
        if name == "gym":
            check_gym_render(pol.config.env)
        fps = 1.0 / pol.config.env.control_dt if name == "sim" else 30.0
        video = VideoFile(args.video, fps)
    try:
        if name == "sim":
            from ipk_jax.envs.gym_env import _jax_env  # the process's one env per config (its jitted step shared)

            env = _jax_env(pol.config.env)
            frames = SimFrames(env, args.camera or "both") if video is not None else None
            try:
                rows = sim_episodes(pol, env, args.episodes, args.seed, args.max_steps, frames, video)
            finally:
                if frames is not None:
                    frames.close()
        else:
            rows = gym_episodes(pol, args.episodes, args.seed, args.max_steps, video)
    finally:
        if video is not None:
            video.close()
    csv = args.csv or args.run_dir / f"eval-{args.policy}.csv"
    csv.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(csv, rows_to_csv(rows))
    for r in rows:
        extra = f"  waypoints {r['waypoints']:2d}" if "waypoints" in r else ""
        print(
            f"episode {r['episode']}: return {r['episode_return']:8.2f}  task length {r['task_length']:3d}"
            f"{extra}  ({r['outcome']})"
        )
    returns = np.array([r["episode_return"] for r in rows])
    lengths = np.array([r["task_length"] for r in rows])
    print(
        f"{pol.label} of {args.run_dir} (epoch {pol.epoch}): mean return {returns.mean():.2f} ± "
        f"{returns.std():.2f}, mean task length {lengths.mean():.1f} over {len(rows)} episodes"
    )
    print(f"wrote {csv}" + (f" and {args.video}" if args.video is not None else ""))
    return rows


def main(argv: list[str] | None = None) -> None:
    # MuJoCo picks its GL backend when first imported: offscreen EGL unless told otherwise.
    if not os.environ.get("MUJOCO_GL") and not os.environ.get("DISPLAY"):
        os.environ["MUJOCO_GL"] = "egl"
    from ipk_jax import compile_cache
    from ipk_jax.checkpoint import CheckpointCorruptError
    from ipk_jax.exits import fail

    args = parse_args(argv)
    compile_cache.enable()
    try:
        run(args)
    except (
        ValueError,
        CheckpointCorruptError,
    ) as err:  # a bad argument, a damaged prior.json, every checkpoint damaged
        fail(err)


if __name__ == "__main__":
    main()
