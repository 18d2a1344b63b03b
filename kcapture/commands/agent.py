"""`kcapture agent`: run on every sensor PC; the server's `kcapture capture` and `kcapture run
--studio` drive it over an authenticated TCP control channel."""

from __future__ import annotations

import argparse
import sys

from kcapture.commands.args import host_port

DEFAULT_LISTEN = ("127.0.0.1", 9751)


def register(sub) -> None:
    p = sub.add_parser(
        "agent",
        help="the sensor PC's agent: device, control channel, body stream",
        description="Open the sensor (a Kinect v2 through kinect-next, or one sensor "
        "of the simulated studio) and wait for the server's commands on a "
        "TCP control channel authenticated with the studio token.",
    )
    p.add_argument("--device", choices=("sim", "kinect2"), default="sim", help="default sim")
    p.add_argument("--name", default="k0", help="the sensor's name in the session (default k0)")
    p.add_argument("--sensor-id", type=int, default=0, help="the sensor id of its datagrams (default 0)")
    p.add_argument(
        "--listen",
        type=host_port,
        default=DEFAULT_LISTEN,
        metavar="HOST:PORT",
        help="control channel address (default 127.0.0.1:9751; a studio says 0.0.0.0:9751)",
    )
    p.add_argument("--token-file", required=True, metavar="FILE", help="the studio's shared token")
    p.add_argument(
        "--allow-server",
        action="append",
        default=[],
        metavar="IP",
        help="accept control connections only from this address (repeatable)",
    )
    p.add_argument("--serial", help="kinect2: the unit's serial to report (default kinect2@HOSTNAME)")
    sim = p.add_argument_group("simulated device (--device sim)")
    sim.add_argument("--sim-seed", type=int, default=0)
    sim.add_argument("--sim-layout", default="ring", help="front-back, ring or arc (default ring)")
    sim.add_argument("--sim-sensors", type=int, default=3, help="sensors of the simulated rig (default 3)")
    sim.add_argument("--sim-index", type=int, default=0, help="which of them this agent is (default 0)")
    sim.add_argument("--sim-people", type=int, default=1, help="people in the room (default 1)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import signal
    import socket
    import threading

    from kcapture.devices import open_device
    from kcapture.studio.agent import Agent, AgentOptions
    from kcapture.studio.config import SENSOR_NAME
    from kcapture.studio.control import read_token

    if not SENSOR_NAME.match(args.name):
        raise ValueError(f"--name: {args.name[:40]!r} is not a plain sensor name")
    if not 0 <= args.sensor_id < 65535:
        raise ValueError(f"--sensor-id: expected 0 to 65534, got {args.sensor_id}")
    for ip in args.allow_server:
        socket.inet_aton(ip)
    token = read_token(args.token_file)
    if args.device == "sim":
        device = open_device(
            "sim",
            sensor_id=args.sensor_id,
            seed=args.sim_seed,
            layout=args.sim_layout,
            n_sensors=args.sim_sensors,
            index=args.sim_index,
            people=args.sim_people,
        )
    else:
        device = open_device("kinect2", sensor_id=args.sensor_id, serial=args.serial)
    device.open()
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind(args.listen)
    except OSError as e:
        device.close()
        raise OSError(f"cannot listen on {args.listen[0]}:{args.listen[1]} ({e.strerror})") from e
    sock.listen(4)
    host, port = sock.getsockname()
    info = device.info
    print(
        f"kcapture agent {args.name}: sensor id {args.sensor_id}, {info.kind} device {info.serial}, "
        f"listening on {host}:{port}",
        file=sys.stderr,
        flush=True,
    )
    stop = threading.Event()
    agent = Agent(device, AgentOptions(args.name, args.sensor_id, token, tuple(args.allow_server)))
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        agent.serve(sock, stop)
    except KeyboardInterrupt:
        pass
    finally:
        sock.close()
        device.close()
        refused = ", ".join(f"{k} {v}" for k, v in sorted(agent.refused.items())) or "none"
        print(
            f"kcapture agent {args.name}: stopped; refused control messages: {refused}",
            file=sys.stderr,
            flush=True,
        )
    return 0
