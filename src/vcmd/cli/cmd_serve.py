"""``vcmd serve CONFIG``: the daemon systemd runs (see docs/daemon.md and vcmd.daemon).

A config error refuses the start with one line (on stderr, so in the journal) and exit 1;
systemd's ``RestartPreventExitStatus=1`` keeps it from retrying a config that cannot work.
"""

from __future__ import annotations

import os


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "serve", help="run the controller as a service: control loop in real time plus a control socket",
        description="Load and validate CONFIG, open its devices with every axis disabled, run the control "
                    "loop in real time (the simulator too) and serve the control socket for vcmctl. "
                    "Speaks systemd's notify protocol (READY, STATUS, WATCHDOG from the loop, STOPPING). "
                    "SIGTERM/SIGINT: every axis to rest at zero current, amplifiers disabled, recording "
                    "closed, exit 0.")
    p.add_argument("config", help="YAML config, for example /etc/vcmd/vcmd.yaml")
    p.add_argument("--socket", metavar="PATH", help="control socket (default: the config's daemon.socket_path)")
    p.add_argument("--recordings", metavar="DIR",
                   help="where relative recording names go (default: daemon.recordings_dir)")
    p.set_defaults(func=cmd_serve)


#: what a first start asks systemd for while the kernel compiles (28 s on the CI machine)
COMPILE_ALLOWANCE_S = 300.0


def cmd_serve(args) -> int:
    from .. import config as cfgmod
    from .. import journal as jl
    from ..daemon import Daemon
    from ..journal import Journal
    from ..notify import Notifier
    from ..server import Server
    from .common import prepare_kernel

    journal = Journal(prefix=bool(os.environ.get("JOURNAL_STREAM") or os.environ.get("NOTIFY_SOCKET")
                                  or os.environ.get("VCMD_LOG_PRIORITY")))
    cfg = cfgmod.load(args.config)
    if cfg.daemon.socket_mode & 0o002:
        # only reachable through daemon.unsafe_world_writable_socket: say so where the admin looks
        journal.write(jl.WARNING, f"socket mode {cfg.daemon.socket_mode:04o}: every local user may command "
                                  "the stage (daemon.unsafe_world_writable_socket)")
    # compiled (first run) or loaded before the daemon exists: READY=1 means the loop is ready.
    # A first compile takes longer than the unit's TimeoutStartSec allows a hung start, so it
    # asks systemd for the time it needs
    notifier = Notifier()

    def compiling(message: str) -> None:
        journal.write(jl.NOTICE, message)
        notifier.extend_start(COMPILE_ALLOWANCE_S, message)
    warm = prepare_kernel(compiling)
    if warm.compiled:
        journal.write(jl.NOTICE, f"control kernel compiled in {warm.seconds:.1f} s; cached for the next start")
    daemon = Daemon(cfg, journal=journal, notifier=notifier, recordings_dir=args.recordings)
    socket_path = args.socket or cfg.daemon.socket_path
    return daemon.run(lambda d: Server(d, socket_path, mode=cfg.daemon.socket_mode,
                                       group=cfg.daemon.socket_group))
