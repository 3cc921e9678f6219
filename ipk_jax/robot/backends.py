"""The hardware the robot's session talks to: a camera, the serial motor driver and what places
the target, or their simulated stand-ins of `--camera sim --port sim` (the simulator's tip camera
and the simulated firmware on a pseudo-terminal, on one simulated robot)."""

from __future__ import annotations

import dataclasses
from typing import Any

from ipk_jax.envs.continuum import EnvConfig
from ipk_jax.robot.command import RealCommand


class StaticRig:
    """Hardware: the target is placed (or moved along its route) by the operator or its own
    mover, on its own clock (`--env.target-motion clock`: the paper's looping video); the loop
    waits up to --safety.start-timeout-s for it at each episode's start."""

    def start_episode(self) -> None:
        pass

    def hold_target(self, hold: bool) -> None:
        pass

    def advance_target(self) -> None:
        pass  # its mover's own business (hardware runs are `clock`: `RealCommand.check_target_motion`)

    route = None  # which route the target follows: unknown to the host


class SimRig:
    """The simulator's target: a new route per episode; pinned during calibration; with
    'advance', moved on to its next waypoint when the host has scored its centring."""

    def __init__(self, world):
        self.world = world

    def start_episode(self) -> None:
        self.world.new_route()

    def hold_target(self, hold: bool) -> None:
        self.world.hold_target(hold)

    def advance_target(self) -> None:
        self.world.advance_target()

    @property
    def route(self) -> int:
        """Which of the world's routes the target follows (`SimWorld.routes`, `sim_world.route_key`)."""
        return self.world.routes


@dataclasses.dataclass
class Backends:
    """The hardware (or its simulated stand-ins) the loop talks to."""

    camera: Any  # FrameSource
    driver: Any  # MotorDriver
    rig: Any
    world: Any = None  # SimWorld with 'sim'
    firmware: Any = None  # SimFirmware with 'sim'

    def close(self) -> None:
        for part in (self.driver, self.camera, self.firmware):
            if part is not None:
                try:
                    part.close()
                except Exception:  # noqa: BLE001
                    pass

    def __enter__(self) -> "Backends":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def sim_env_config(env: EnvConfig) -> EnvConfig:
    """The simulated robot's config: the task's, with the mode and task length (which only
    change the env's reward and truncation, unused by the firmware) at their defaults, so every
    mode shares one compiled env step."""
    return dataclasses.replace(env, mode=EnvConfig.mode, task_length=EnvConfig.task_length)


def open_backends(cmd: RealCommand, sim_env=None) -> Backends:
    """Camera, motor driver and target rig for `cmd`: the simulated ones for 'sim' (built on
    `sim_env`, a ContinuumEnv, if given, to reuse its compiled step)."""
    from ipk_jax.robot.camera import OpenCVCamera, SimCamera
    from ipk_jax.robot.driver import MotorDriver

    if cmd.simulated:
        from ipk_jax.envs import ContinuumEnv
        from ipk_jax.robot.firmware_sim import SimFirmware
        from ipk_jax.robot.sim_world import SimWorld

        env = sim_env if sim_env is not None else ContinuumEnv(sim_env_config(cmd.env))
        world = SimWorld(env, seed=cmd.run.seed)
        firmware = SimFirmware(
            world,
            travel=cmd.env.motor_travel,
            settle_steps=cmd.sim.settle_steps,
            watchdog_s=cmd.sim.watchdog_s,
            period_s=cmd.control_period_s if cmd.realtime else 0.0,
        )
        port = firmware.start()
        try:
            driver = MotorDriver(port, cmd.driver)
        except BaseException:
            firmware.close()
            raise
        camera = SimCamera(world, fast=cmd.sim.fast_render or cmd.realtime, streaming=cmd.realtime)
        return Backends(camera, driver, SimRig(world), world, firmware)
    camera = OpenCVCamera(cmd.camera)
    try:
        driver = MotorDriver(cmd.port, cmd.driver)
    except BaseException:
        camera.close()
        raise
    return Backends(camera, driver, StaticRig())
