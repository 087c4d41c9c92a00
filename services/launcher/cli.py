"""Commands of the launcher room: the services (``segmenter``, ``composer``, ``servo``,
``sim serve``), each its own process on the bus, and ``up``, which runs them all.
Registration declares arguments only; each handler imports its service (and torch, pymunk)
when it runs.
"""

from __future__ import annotations

import argparse

from services.cli import subcommand_group


def _segmenter(args: argparse.Namespace) -> int:
    from services.segmenter.service import serve

    return serve(args)


def _composer(args: argparse.Namespace) -> int:
    from services.composer.service import serve

    return serve(args)


def _servo(args: argparse.Namespace) -> int:
    from services.servo.service import serve

    return serve(args)


def _sim(args: argparse.Namespace) -> int:
    from services.sim.service import serve

    return serve(args)


def _up(args: argparse.Namespace) -> int:
    from services.launcher.up import run_up

    return run_up(args)


def register(sub: argparse._SubParsersAction) -> None:
    from services.composer import service as composer
    from services.launcher import up
    from services.segmenter import service as segmenter
    from services.servo import service as servo
    from services.sim import service as sim

    p = sub.add_parser(
        "segmenter",
        help="run the segmenter service (camera frames + task prompts -> masks)",
        description=(
            "Segment the camera frames of every robot with an active task, with that task's "
            "prompt, and publish masks. Robots are shared among the live segmenter instances by "
            "rendezvous hashing; the frames of several robots go through one forward pass."
        ),
    )
    segmenter.add_arguments(p)
    p.set_defaults(func=_segmenter)

    p = sub.add_parser(
        "composer",
        help="run the composer service (masks -> constraint errors)",
        description="Turn masks into constraint errors and keypoints, or 'target lost'.",
    )
    composer.add_arguments(p)
    p.set_defaults(func=_composer)

    p = sub.add_parser(
        "servo",
        help="run the servo service (constraints + joints -> commands, task status)",
        description=(
            "Drive each robot's task with the Broyden UIBVS controller: joint commands from "
            "constraint errors and joint states, task status with its error history, a "
            "watchdog that holds the arm when constraints go stale, and the grasp sequence."
        ),
    )
    servo.add_arguments(p)
    p.set_defaults(func=_servo)

    # `promptservo sim` is the sim room's group (`sim run`, ...): the service joins it as
    # `promptservo sim serve`, creating the group when the sim room has not.
    p = subcommand_group(
        sub,
        "sim",
        help="the simulator",
        description="Simulator commands: run the simulated robots on the bus, or a grasp loop.",
    ).add_parser(
        "serve",
        help="run the simulated robots on the bus (camera frames, joint states; commands)",
        description=(
            "Simulate N planar arms with eye-in-hand cameras, each over its own grasp scene: "
            "publish camera frames and joint states, apply joint and gripper commands, judge "
            "each task's grasp, and write its video and error plot."
        ),
    )
    sim.add_arguments(p)
    p.set_defaults(func=_sim)

    p = sub.add_parser(
        "up",
        help="run the router and every service as separate processes on this machine",
        description=(
            "Start the Zenoh router, the segmenter(s), composer, servo, sim and the REST "
            "gateway as separate processes, wait until all are live, stream their logs with a "
            "[name] prefix, and stop them all on Ctrl-C or SIGTERM."
        ),
    )
    up.add_arguments(p)
    p.set_defaults(func=_up)
