"""``mocapstream control``: send one remote command (MocapApi's) over TCP and print its Result.

Axis Studio, or ``mocapstream replay --tcp-listen``, answers on the connection that carries the
frames (docs/PROTOCOL.md, "Remote commands"). Exit status 0 when the Result's code is success,
1 on a failure code, a timeout or a connection that cannot be made, 2 on usage.
"""

from __future__ import annotations

import argparse

HELP = "Send a remote command (start/stop capture or recording, calibrate...) over TCP."

LIVE = False

#: action -> (MocapApi command, its options: (flag, JSON field, required, help))
ACTIONS: dict[str, tuple[str, tuple[tuple[str, str, bool, str], ...]]] = {
    "start-capture": ("StartCapture", (("--device-radio", "DeviceRadio", False,
                                        "the DeviceRadio field"),)),
    "stop-capture": ("StopCapture", (("--extra", "ExtraFlag", False,
                                      "ExtraFlag: Hibernate (default) or PowerOff"),)),
    "start-recording": ("StartRecored", (("--take", "TakeName", True, "the take's name"),)),
    "stop-recording": ("StopRecored", ()),
    "zero-position": ("ZeroPosition", (("--avatar", "AvatarName", True, "the avatar"),)),
    "calibrate": ("CalibrateMotion", (("--avatar", "AvatarName", True, "the avatar"),
                                      ("--device-radio", "DeviceRadio", False,
                                       "the DeviceRadio field"))),
    "resume-original-posture": ("ResumeOriginalPosture",
                                (("--avatar", "AvatarName", True, "the avatar"),)),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from .contract import EXIT_USAGE, ArgumentParser, host_port, one_line, positive_float

    class ActionParser(ArgumentParser):
        """An action's usage error, said as the command's (``mocapstream control: ...``)."""

        def error(self, message: str) -> None:  # type: ignore[override]
            import sys

            command, action = self.prog.rsplit(" ", 1)
            sys.stderr.write(f"{command}: {action}: {one_line(message)}; see "
                             f"'{self.prog} --help'\n")
            raise SystemExit(EXIT_USAGE)

    parser.add_argument("--tcp", required=True, metavar="HOST:PORT",
                        type=host_port(default_host="127.0.0.1", destination=True),
                        help="Axis Studio's TCP server, or a replay's --tcp-listen address")
    parser.add_argument("--timeout", type=positive_float, default=5.0, metavar="S",
                        help="seconds to connect, and again to wait for the Result (default 5)")
    parser.add_argument("--json", action="store_true",
                        help="print the Result (and notifications) as one JSON object")
    sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True,
                                parser_class=ActionParser)
    for action, (name, options) in ACTIONS.items():
        p = sub.add_parser(action, help=f"send {name}", description=f"Send {name}.")
        for flag, field, required, text in options:
            if flag == "--extra":
                p.add_argument(flag, dest=field, choices=("Hibernate", "PowerOff"),
                               default="Hibernate", help=text)
            elif flag == "--device-radio":
                p.add_argument(flag, dest=field, type=int, metavar="N", help=text)
            else:
                p.add_argument(flag, dest=field, required=required, metavar="NAME", help=text)


def run(args: argparse.Namespace) -> int:
    import asyncio
    import json
    import sys

    from .contract import EXIT_OK, Failure

    name, options = ACTIONS[args.action]
    fields = {f: getattr(args, f) for _, f, _, _ in options if getattr(args, f) is not None}

    async def send() -> tuple:
        from ..live import Receiver

        async with Receiver(udp=None, tcp=args.tcp, idle_timeout=None, capacity=16,
                            backoff_max=0.5) as rx:
            res = await rx.command(name, timeout=args.timeout, check=False, **fields)
            notes = []
            if res.ok and name in ("StartRecored", "StopRecored"):
                event = "RecordStarted" if name == "StartRecored" else "RecordFinished"
                try:  # the notification follows the Result; a peer may send none
                    notes.append(await rx.wait_notification(event, timeout=min(1.0,
                                                                               args.timeout)))
                except TimeoutError:
                    pass
            return res, notes

    res, notes = asyncio.run(send())
    if args.json:
        print(json.dumps({"result": res.to_json(),
                          "notifications": [n.to_json() for n in notes]}), flush=True)
    else:
        print(f"{res.command} (Index {res.index}): code {res.code}: {res.message}", flush=True)
        for n in notes:
            print(f"{n.event}: {json.dumps(n.body)}", flush=True)
    sys.stdout.flush()
    if not res.ok:
        raise Failure(f"{res.command} failed with code {res.code}: {res.message}")
    return EXIT_OK
