"""``companion``: offline training, evaluation, plots and the demo.

Every command prints a one-line error (``companion: error: ...``) and exits 2 on bad input
such as a broken mission file or a checkpoint that is not ours; never a traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from companion.core.step import load_policy, make_policy
from companion.core.weights import CheckpointError
from companion.offline.evaluate import (
    PolicyFn,
    evaluate,
    gradient_policy,
    model_policy,
    random_policy,
    search_policy,
)
from companion.offline.plots import plot_final_positions, plot_scores
from companion.offline.train import train
from companion.onboard.episodes import fly_episodes
from companion.onboard.link import LinkError
from missions import NO_SAFETY, Mission, MissionError, load_mission, parse_overrides

if TYPE_CHECKING:
    from companion.core.policy import ActorCritic
    from companion.onboard.agent import Agent, FlyOptions
    from companion.onboard.learner import OnboardLearner
    from companion.onboard.link import VehicleLink
    from companion.onboard.swarm_link import SwarmLink
    from fedserver.client import BackgroundClient

DEFAULT_MISSION = "paper_gas_search"
_Commands = argparse._SubParsersAction  # the sub-command registry of the top parser
TENSORBOARD_HELP = "also write TensorBoard events here (the 'tensorboard' extra)"


def main(argv: Sequence[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except (MissionError, CheckpointError, ValueError, OSError) as exc:
        print(f"companion: error: {exc}", file=sys.stderr)
        return 2
    except LinkError as exc:  # the vehicle could not be flown: refused, no answer, lost
        print(f"companion: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("companion: interrupted", file=sys.stderr)
        return 130


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="companion", description=__doc__)
    sub = p.add_subparsers(required=True, metavar="COMMAND")

    _add_train(sub)
    _add_evaluate(sub)
    _add_plot(sub)
    _add_fly(sub)
    _add_demo(sub)
    _add_experiment(sub)
    _add_swarm(sub)
    return p


def _add_train(sub: _Commands) -> None:
    t = sub.add_parser("train", help="offline training against the bundled simulator")
    t.add_argument("--mission", default=DEFAULT_MISSION, help="mission file or bundled name")
    t.add_argument("--agents", type=int, default=None, help="UAVs (default: the mission's)")
    t.add_argument(
        "--episodes",
        type=int,
        default=None,
        help="training episodes (default: the mission's learning.episodes, 1000 unless set)",
    )
    t.add_argument("--mode", choices=("frl", "central", "independent"), default="frl")
    t.add_argument(
        "--federation",
        choices=("channel", "http"),
        default="channel",
        help="FRL rounds through the simulated channel, or a real fedserver on loopback",
    )
    t.add_argument("--seed", type=int, default=0)
    t.add_argument(
        "--state",
        choices=("paper", "extended", "search", "belief", "guided"),
        default=None,
        help="override the mission's learning.state",
    )
    _add_safety(t)
    t.add_argument("--threads", type=int, default=None, help="torch threads (default 1)")
    _add_set(t)
    t.add_argument("--out", type=Path, required=True, help="output folder")
    t.add_argument("--tensorboard", type=Path, metavar="DIR", help=TENSORBOARD_HELP)
    t.add_argument("--no-progress", action="store_true")
    t.set_defaults(func=_cmd_train)


def _add_evaluate(sub: _Commands) -> None:
    e = sub.add_parser("evaluate", help="evaluate on unseen maps")
    e.add_argument("--mission", default=DEFAULT_MISSION)
    src = e.add_mutually_exclusive_group(required=True)
    src.add_argument("--model", type=Path, help="checkpoint (model.safetensors)")
    src.add_argument(
        "--policy",
        choices=("gradient", "random", "cast-surge", "infotaxis"),
        help="a baseline policy (docs/baselines.md)",
    )
    e.add_argument(
        "--shared-belief", action="store_true", help="infotaxis: one belief for the swarm"
    )
    e.add_argument("--episodes", type=int, default=100)
    e.add_argument("--agents", type=int, default=None)
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--sample", action="store_true", help="sample actions (default: greedy)")
    e.add_argument("--arrival", choices=("onboard", "truth"), default="onboard")
    _add_safety(e)
    _add_set(e)
    e.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    e.set_defaults(func=_cmd_evaluate)


def _add_plot(sub: _Commands) -> None:
    pl = sub.add_parser("plot", help="score curves (Fig. 5) and final positions (Fig. 6)")
    pl.add_argument("runs", nargs="+", type=Path, help="episodes.csv files or run folders")
    pl.add_argument("--out", type=Path, required=True, help="output folder for PNGs")
    pl.set_defaults(func=_cmd_plot)


def _add_fly(sub: _Commands) -> None:
    f = sub.add_parser("fly", help="fly a real or simulated autopilot over MAVLink")
    f.add_argument(
        "--connect",
        required=True,
        help="pymavlink URL: udpin:0.0.0.0:14540, tcp:HOST:5760, /dev/ttyACM0",
    )
    f.add_argument("--baud", type=int, default=57600, help="serial links only")
    f.add_argument(
        "--link",
        choices=("pymavlink", "mavsdk"),
        default="pymavlink",
        help="MAVLink backend; mavsdk takes MAVSDK URLs (udpin://HOST:PORT, tcpout://HOST:PORT)",
    )
    f.add_argument("--mission", default=DEFAULT_MISSION)
    src_f = f.add_mutually_exclusive_group()
    src_f.add_argument("--model", type=Path, help="checkpoint to fly (and learn from)")
    src_f.add_argument(
        "--policy",
        choices=("gradient", "cast-surge", "infotaxis"),
        help="fly a baseline policy (docs/baselines.md)",
    )
    f.add_argument(
        "--learn",
        action=argparse.BooleanOptionalAction,
        default=False,
        help="keep training the model on board (a fresh one without --model)",
    )
    f.add_argument(
        "--fedserver",
        action="append",
        default=[],
        metavar="URL",
        help="federation server (repeat for several paths)",
    )
    f.add_argument("--client-id", default=None, help="federation client id (default uav<sysid>)")
    f.add_argument("--token-file", type=Path, help="file holding this UAV's bearer token")
    f.add_argument("--checkpoint", type=Path, help="keep the learned model here; resume from it")
    f.add_argument(
        "--gas",
        choices=("mavlink", "virtual"),
        default="mavlink",
        help="gas from the vehicle's payload messages, or a virtual sensor on the mission's plume",
    )
    f.add_argument("--signing-key", type=Path, help="file with the 32-byte MAVLink 2 key")
    f.add_argument("--end", choices=("land", "rtl", "hold"), default="land")
    f.add_argument("--setpoint-rate", type=float, default=10.0, help="vehicle Hz, >= 5")
    f.add_argument("--time-limit", type=float, default=None, help="vehicle s of search")
    f.add_argument("--no-arm", action="store_true", help="wait for the pilot to arm")
    f.add_argument(
        "--autopilot-fence",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="write the area and altitude band into the autopilot's own geofence, verified,"
        " before arming (default on)",
    )
    f.add_argument(
        "--ready-timeout",
        type=float,
        default=120.0,
        help="wall s to wait for the autopilot to be ready and to accept GUIDED/ARM "
        "(a cold ArduCopter takes ~42 vehicle s)",
    )
    _add_fly_swarm_and_output(f)
    f.set_defaults(func=_cmd_fly)


def _add_fly_swarm_and_output(f: argparse.ArgumentParser) -> None:
    """fly's position sharing, logs, control channel, safety and mission overrides."""
    f.add_argument(
        "--swarm-listen",
        metavar="URL",
        help="share positions with the other companions: this companion reads them here "
        "(udpin:HOST:PORT); each peer is a --swarm-peer",
    )
    f.add_argument(
        "--swarm-peer",
        action="append",
        default=[],
        metavar="URL",
        help="another companion's --swarm-listen, as udpout:HOST:PORT (repeat per peer)",
    )
    f.add_argument("--log", type=Path, help="flight log, JSON lines")
    f.add_argument("--summary", type=Path, help="write the summary JSON here")
    f.add_argument(
        "--control",
        choices=("none", "stdio"),
        default="none",
        help='stdio: fly one episode per JSON line on stdin ({"episode": K}; '
        '{"stop": true} lands and ends), the flight log as JSON lines on stdout '
        "(how companion swarm drives its companions)",
    )
    _add_safety(f)
    _add_set(f)


def _add_demo(sub: _Commands) -> None:
    d = sub.add_parser("demo", help="train FRL on the default mission, evaluate, plot")
    d.add_argument("--mission", default=DEFAULT_MISSION)
    d.add_argument("--episodes", type=int, default=500)
    _add_safety(d)
    d.add_argument("--eval-episodes", type=int, default=50)
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--out", type=Path, default=Path("runs/demo"))
    d.add_argument("--tensorboard", type=Path, metavar="DIR", help=TENSORBOARD_HELP)
    d.set_defaults(func=_cmd_demo)


def _add_swarm(sub: _Commands) -> None:
    s = sub.add_parser(
        "swarm",
        help="the whole system: a fedserver, the vehicles and one companion process per UAV,"
        " flying and learning episode after episode, with a ground-station page",
    )
    s.add_argument("--mission", default="quick", help="mission file or bundled name")
    s.add_argument("-n", "--uavs", type=int, default=None, help="UAVs (default: the mission's)")
    s.add_argument("--episodes", type=int, default=100)
    s.add_argument(
        "--learn",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="learn on board and federate (default); --no-learn flies --model (or gradient)",
    )
    s.add_argument("--model", type=Path, help="checkpoint to start from (or to fly)")
    s.add_argument("--speedup", type=float, default=10.0, help="simulator time / wall time")
    s.add_argument("--flavour", choices=("px4", "ardupilot"), default="px4")
    s.add_argument(
        "--vehicle",
        action="append",
        default=[],
        metavar="URL",
        help="fly these autopilots (pymavlink URLs, one per UAV) instead of the simulator; "
        "each episode is a sortie the operator starts with Enter",
    )
    s.add_argument(
        "--gas",
        choices=("mavlink", "virtual"),
        default="mavlink",
        help="the companions' gas: the vehicle's payload messages, or a virtual sensor on the "
        "mission's plume (for SITLs and vehicles without a gas sensor)",
    )
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--out", type=Path, required=True, help="run folder (resumed when there)")
    s.add_argument("--page-port", type=int, default=0, help="ground-station page port (0: any)")
    s.add_argument("--no-page", action="store_true", help="no ground-station page")
    s.add_argument("--no-progress", action="store_true")
    _add_safety(s)
    _add_set(s)
    s.set_defaults(func=_cmd_swarm)


def _cmd_swarm(args: argparse.Namespace) -> int:
    from companion.swarm.run import SwarmOptions, run_swarm

    _positive("episodes", args.episodes)
    _positive("uavs", args.uavs)
    if not args.speedup > 0:
        raise ValueError(f"--speedup must be positive, got {args.speedup}")
    for url in args.vehicle:
        _check_url("pymavlink", url)
    opts = SwarmOptions(
        out=args.out,
        mission=args.mission,
        n=args.uavs,
        episodes=args.episodes,
        learn=args.learn,
        model=args.model,
        speedup=args.speedup if not args.vehicle else 1.0,
        flavour=args.flavour,
        vehicles=list(args.vehicle),
        gas=args.gas,
        seed=args.seed,
        overrides=parse_overrides(args.set),
        no_safety=args.no_safety,
        page=not args.no_page,
        page_port=args.page_port,
        progress=not args.no_progress,
    )
    try:
        return run_swarm(opts)
    except RuntimeError as err:  # a process of the run would not start: one line, exit 1
        print(f"companion: error: swarm: {err}".splitlines()[0], file=sys.stderr)
        return 1


def _add_safety(p: argparse.ArgumentParser) -> None:
    """The one spelling of the safety settings in every command: they are the mission's
    ``safety.*`` fields (``--set safety.battery_rtl_percent=30``), and ``--no-safety`` turns
    the separation and obstacle rules off (the paper's setting, as the ``paper_bare``
    mission)."""
    p.add_argument(
        "--no-safety",
        action="store_true",
        help="without the separation and obstacle rules (the paper has neither; on by default)."
        " Every safety setting is a mission field: --set safety.min_separation=3,"
        " safety.battery_rtl_percent, safety.link_timeout_s, safety.stale_s, ...",
    )


def _add_set(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override a mission field, e.g. --set sensors.noise_variance=0.3 (YAML value)",
    )


def _mission(args: argparse.Namespace, state: str | None = None) -> Mission:
    overrides: dict[str, object] = parse_overrides(getattr(args, "set", []))
    if state is not None:
        overrides["learning.state"] = state
    if getattr(args, "no_safety", False):
        overrides = {**NO_SAFETY, **overrides}  # an explicit --set safety.* still wins
    if getattr(args, "threads", None) is not None:
        overrides["learning.torch_threads"] = args.threads
    return load_mission(args.mission, overrides)


def _positive(name: str, value: int | None) -> None:
    if value is not None and value < 1:
        raise ValueError(f"--{name} must be at least 1, got {value}")


def _cmd_train(args: argparse.Namespace) -> int:
    _positive("agents", args.agents)
    mission = _mission(args, args.state)
    episodes = mission.learning.episodes if args.episodes is None else args.episodes
    _positive("episodes", episodes)
    result = train(
        mission,
        mode=args.mode,
        n_agents=args.agents,
        episodes=episodes,
        seed=args.seed,
        out_dir=args.out,
        progress=not args.no_progress,
        federation=args.federation,
        tensorboard=args.tensorboard,
    )
    print(
        f"trained {args.mode} on {mission.name}: {result.env_steps} agent-steps in "
        f"{result.wall_time_s:.1f} s, final average score {result.final_score_avg100:.2f}"
    )
    print(f"episodes: {result.csv_path}\nupdates:  {result.csv_path.parent / 'updates.csv'}")
    print(f"model:    {result.model_path}")
    return 0


def _decider(args: argparse.Namespace, mission: Mission) -> tuple[PolicyFn, Mission, str]:
    if args.model is not None:
        policy, mission = load_policy(args.model, mission)
        label = f"model {args.model} ({'sampled' if args.sample else 'greedy'})"
        return model_policy(policy, greedy=not args.sample, seed=args.seed), mission, label
    if args.policy == "gradient":
        return gradient_policy(), mission, "gradient following"
    if args.policy in ("cast-surge", "infotaxis"):
        shared = args.policy == "infotaxis" and args.shared_belief
        label = args.policy + (" (shared belief)" if shared else "")
        return search_policy(args.policy, args.seed, shared=shared), mission, label
    return random_policy(args.seed), mission, "random"


def _cmd_evaluate(args: argparse.Namespace) -> int:
    _positive("episodes", args.episodes)
    _positive("agents", args.agents)
    torch.set_num_threads(1)
    mission = _mission(args)
    decide, mission, label = _decider(args, mission)
    result = evaluate(
        mission,
        decide,
        episodes=args.episodes,
        seed=args.seed,
        arrival=args.arrival,
        n_agents=args.agents,
    )
    summary = {"policy": label, "mission": mission.name, **result.summary}
    if args.json:
        print(json.dumps(summary))
    else:
        _print_summary(summary)
    return 0


def _print_summary(summary: dict[str, object]) -> None:
    for key, value in summary.items():
        if isinstance(value, float):
            value = f"{value:.3f}"
        print(f"{key:>26}: {value}")


def _csv_of(path: Path) -> Path:
    return path / "episodes.csv" if path.is_dir() else path


def _cmd_plot(args: argparse.Namespace) -> int:
    args.out.mkdir(parents=True, exist_ok=True)
    runs = [(_csv_of(p).parent.name, _csv_of(p)) for p in args.runs]
    for _, csv_path in runs:
        if not csv_path.is_file():
            raise ValueError(f"{csv_path}: no such episodes.csv")
    scores = plot_scores(runs, args.out / "scores.png")
    positions = plot_final_positions(runs[0][1], args.out / "final_positions.png")
    print(f"plots: {scores}\n       {positions}")
    return 0


_PYMAVLINK_SCHEMES = ("udpin:", "udpout:", "udp:", "udpbcast:", "tcp:", "tcpin:")
_MAVSDK_SCHEMES = (
    "udpin://",
    "udpout://",
    "udp://",
    "tcpin://",
    "tcpout://",
    "tcp://",
    "serial://",
)


def _check_url(backend: str, url: str) -> None:
    """A URL the chosen backend takes, else a one-line error that says which one would."""
    if backend == "mavsdk":
        if not url.startswith(_MAVSDK_SCHEMES):
            raise ValueError(
                f"--connect {url}: not a MAVSDK URL (udpin://HOST:PORT, tcpout://HOST:PORT, "
                "serial:///dev/ttyACM0:57600); pymavlink URLs need --link pymavlink"
            )
    elif "://" in url or not (url.startswith(_PYMAVLINK_SCHEMES) or url.startswith("/")):
        raise ValueError(
            f"--connect {url}: not a pymavlink URL (udpin:HOST:PORT, tcp:HOST:PORT, "
            "/dev/ttyACM0); MAVSDK URLs need --link mavsdk"
        )


class _ProgressLine:
    """The agent's waiting line on stderr: rewritten in place on a terminal, one line per
    change of reason otherwise (a log file stays readable)."""

    def __init__(self) -> None:
        self.tty = sys.stderr.isatty()
        self.last = ""

    def __call__(self, line: str) -> None:
        if self.tty:
            print(f"\r\033[K{line}", end="", file=sys.stderr, flush=True)
            self.last = line
            return
        reason = line.rsplit(" (", 1)[0]
        if reason != self.last:
            self.last = reason
            print(line, file=sys.stderr, flush=True)

    def finish(self) -> None:
        """End a line left open on a terminal."""
        if self.tty and self.last:
            print(file=sys.stderr, flush=True)
            self.last = ""


def _swarm_link(args: argparse.Namespace, link: VehicleLink, mission: Mission) -> SwarmLink:
    """The position sharing of ``--swarm-listen``/``--swarm-peer``, under the vehicle's id."""
    from companion.onboard.swarm_link import SwarmLink
    from swarm_common.geodesy import GeodeticFrame

    for url in (args.swarm_listen, *args.swarm_peer):
        _check_url("pymavlink", url)
    link.wait_autopilot(args.ready_timeout)
    origin = mission.area.origin
    frame = GeodeticFrame(origin.lat, origin.lon, origin.alt)
    return SwarmLink(args.swarm_listen, args.swarm_peer, frame, int(link.target_system or 1))


def _cmd_fly(args: argparse.Namespace) -> int:
    if not args.setpoint_rate >= 5.0:
        raise ValueError(f"--setpoint-rate must be at least 5 Hz, got {args.setpoint_rate}")
    torch.set_num_threads(1)
    policy, mission = _fly_policy(args, _mission(args))
    options = _fly_options(args, mission)
    if args.swarm_peer and args.swarm_listen is None:
        raise ValueError("--swarm-peer needs --swarm-listen (where the peers send theirs)")
    link = _open_link(args, mission)
    try:
        summary = _fly_with(args, link, mission, policy, options)
    finally:
        link.close()
    if args.summary is not None:
        args.summary.write_text(json.dumps(summary, indent=2))
    if args.control == "stdio":  # stdout is the JSON channel
        return 0
    _print_summary({k: v for k, v in summary.items() if not isinstance(v, (dict, list))})
    return 0 if summary["end_reason"] in ("arrived", "time_limit") else 1


def _fly_policy(args: argparse.Namespace, mission: Mission) -> tuple[ActorCritic | None, Mission]:
    """What ``fly`` flies: a checkpoint (resumed or given), a fresh model to learn, or None
    for the gradient baseline; and the mission with the checkpoint's network shape."""
    if args.policy is None and args.model is None and not args.learn:
        raise ValueError(
            "fly needs --model, --policy NAME (gradient, cast-surge, infotaxis), or --learn"
        )
    if args.policy is not None and args.learn:
        raise ValueError("--learn trains a model; it cannot learn a --policy baseline")
    if args.fedserver and not args.learn:
        raise ValueError("--fedserver needs --learn (only learned weights are federated)")
    resume = args.checkpoint if args.checkpoint is not None and args.checkpoint.exists() else None
    if resume is not None or args.model is not None:
        return load_policy(resume or args.model, mission)
    if args.learn:
        from companion.core.step import perception_config

        obs_dim = perception_config(mission, arrival_concentration=1.0).state_size
        return make_policy(mission, 1, obs_dim, seed=0), mission
    return None, mission


def _fly_options(args: argparse.Namespace, mission: Mission) -> FlyOptions:
    from companion.onboard.agent import FlyOptions

    ep = mission.episode
    return FlyOptions(
        decision_period_s=ep.decision_period,
        setpoint_rate_hz=args.setpoint_rate,
        takeoff_altitude=mission.swarm.start_altitude,
        time_limit_s=args.time_limit
        if args.time_limit is not None
        else ep.max_steps * ep.decision_period,
        end=args.end,
        arm=not args.no_arm,
        ready_timeout_s=args.ready_timeout,
        autopilot_fence=args.autopilot_fence,
    )


def _open_link(args: argparse.Namespace, mission: Mission) -> VehicleLink:
    """The chosen backend's link to ``--connect`` (a one-line error when it cannot open)."""
    from companion.onboard.link import MavlinkLink

    _check_url(args.link, args.connect)
    if args.link == "mavsdk":
        if args.signing_key is not None:
            raise ValueError("--link mavsdk cannot sign: MAVSDK has no MAVLink signing")
        from companion.onboard.link_mavsdk import MavsdkLink

        return MavsdkLink(args.connect, mission)
    try:
        return MavlinkLink(args.connect, mission, baud=args.baud, signing_key=args.signing_key)
    except OSError as err:  # a refused TCP connection, a missing serial device
        raise LinkError(f"--connect {args.connect}: {err.strerror or err}") from err


def _baseline(args: argparse.Namespace) -> str | None:
    """The search baseline ``fly --policy`` names (None: a model, or gradient following)."""
    return args.policy if args.policy in ("cast-surge", "infotaxis") else None


def _fly_with(
    args: argparse.Namespace,
    link: VehicleLink,
    mission: Mission,
    policy: ActorCritic | None,
    options: FlyOptions,
) -> dict[str, Any]:
    """One flight on an open link, with the learner, federation client and swarm link
    that the options ask for; all of them closed again, whatever happens."""
    from companion.onboard.agent import Agent

    learner = background = swarm = None
    try:
        if args.learn:
            from companion.onboard.learner import OnboardLearner

            assert policy is not None
            if args.fedserver:
                from fedserver.client import BackgroundClient, FedClient

                link.wait_autopilot(60.0)
                token = args.token_file.read_text().strip() if args.token_file else None
                client_id = args.client_id or f"uav{link.target_system}"
                background = BackgroundClient(FedClient(args.fedserver, client_id, token))
            learner = OnboardLearner(
                policy,
                mission,
                federation=background,
                checkpoint=args.checkpoint,
                rounds="episode" if args.control == "stdio" else "update",
            )
            if background is not None and args.model is None and not _resumed(args):
                _start_from_global(learner, background)
        if args.swarm_listen is not None:
            swarm = _swarm_link(args, link, mission)
        virtual = None
        if args.gas == "virtual":
            from companion.onboard.virtual_gas import VirtualGas

            virtual = VirtualGas(mission, np.random.default_rng(0))
        progress = _ProgressLine()

        def agent(log: Any) -> Agent:
            return Agent(
                link,
                mission,
                options,
                policy=policy,
                baseline=_baseline(args),
                learner=learner,
                virtual_gas=virtual,
                log_file=log,
                progress=progress,
                swarm=swarm,
            )

        if args.control == "stdio":
            return fly_episodes(link, agent, learner, background)
        try:
            return _run_resumable(agent(args.log))
        finally:
            progress.finish()
    finally:
        if swarm is not None:
            swarm.close()
        if learner is not None:
            learner.close()
        if background is not None:
            background.close()


def _resumed(args: argparse.Namespace) -> bool:
    return args.checkpoint is not None and args.checkpoint.exists()


def _start_from_global(learner: OnboardLearner, background: BackgroundClient) -> None:
    """A fresh on-board model starts from the server's current global model (its own
    random weights would be refused as out of bounds against the server's)."""
    model = background.client.fetch_model()
    if model is None:
        raise LinkError("the federation server sent no global model")
    learner.adopt_global(model.arrays, model.version)


def _run_resumable(agent: Agent) -> dict[str, Any]:
    """``agent.run()``; SIGUSR1 takes control back after an operator override (never on
    its own)."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return agent.run()
    previous = signal.signal(signal.SIGUSR1, lambda *_: agent.request_resume())
    try:
        return agent.run()
    finally:
        signal.signal(signal.SIGUSR1, previous)


def _cmd_demo(args: argparse.Namespace) -> int:
    from companion.offline.demo import run_demo

    _positive("episodes", args.episodes)
    run_demo(
        _mission(args), args.episodes, args.eval_episodes, args.seed, args.out, args.tensorboard
    )
    return 0


def _add_experiment(sub: _Commands) -> None:
    x = sub.add_parser(
        "experiment",
        help="the paper's Section 5 experiments as resumable sweeps over settings and seeds",
    )
    x.add_argument(
        "names",
        nargs="+",
        metavar="NAME",
        help="fig5 fig6 fig7 fig8a fig8b fig9 fig10 fig11 comm baselines, or all (one or more); "
        "beyond the paper: byzantine, search",
    )
    x.add_argument("--out", type=Path, required=True, help="output folder (DIR/NAME/...)")
    x.add_argument("--seeds", type=int, default=None, help="seeds 0..K-1 (default 3; fig6 1)")
    x.add_argument(
        "--episodes", type=int, default=None, help="episodes per run (default: per experiment)"
    )
    x.add_argument("--workers", type=int, default=None, help="worker processes (default 2)")
    x.add_argument("--backend", choices=("local", "ray"), default="local")
    x.add_argument("--address", default=None, help="Ray cluster address (--backend ray)")
    x.add_argument("--mission", default=DEFAULT_MISSION, help="base mission")
    _add_safety(x)
    x.add_argument("--eval-episodes", type=int, default=50, help="unseen maps (baselines, search)")
    x.add_argument(
        "--threshold",
        type=float,
        default=None,
        help="average score to reach (default: 0.8 of an episode's most)",
    )
    x.add_argument(
        "--reevaluate",
        action="store_true",
        help="fly the unseen-map evaluation (baselines) of complete runs again from their "
        "saved models, without retraining",
    )
    x.add_argument(
        "--settings",
        default="",
        metavar="LABEL[,LABEL...]",
        help="only these settings of the experiments (e.g. search's wind,intermittent); "
        "default: every one",
    )
    _add_set(x)
    x.add_argument("--no-progress", action="store_true")
    x.set_defaults(func=_cmd_experiment)


def _cmd_experiment(args: argparse.Namespace) -> int:
    from companion.offline.experiment import SweepOptions, default_workers, run_experiments

    opts = SweepOptions(
        out=args.out,
        seeds=args.seeds,
        episodes=args.episodes,
        workers=args.workers if args.workers is not None else default_workers(),
        backend=args.backend,
        address=args.address,
        mission=args.mission,
        safety=not args.no_safety,
        overrides=parse_overrides(args.set),
        eval_episodes=args.eval_episodes,
        threshold=args.threshold,
        progress=not args.no_progress,
        reevaluate=args.reevaluate,
        only=tuple(label.strip() for label in args.settings.split(",") if label.strip()),
    )
    result = run_experiments(args.names, opts)
    return 1 if result.failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
