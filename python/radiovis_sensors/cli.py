"""The link options of a sender's command line, as the examples take them: the service's
sensors link, the sender's system and component ids, signing, and whether to send the
component's heartbeat."""
from __future__ import annotations

import argparse

from .link import Link, connect
from .sensors import SYSTEM_ID

# The service's sensors link (config/default.toml [links] sensors) as a sender reaches it.
DEFAULT_CONNECT = "udpout:127.0.0.1:14560"


def add_link_arguments(parser: argparse.ArgumentParser, component_id: int, role: str) -> None:
    """Add --connect, --system, --component (default `component_id`), --key, --link-id and
    --no-heartbeat (the `role` component's heartbeat: "radio", "camera") to `parser`."""
    parser.add_argument("--connect", default=DEFAULT_CONNECT,
                        help="the service's sensors link (pymavlink connection string; "
                             "default %(default)s, config/default.toml [links] sensors)")
    parser.add_argument("--system", type=int, default=SYSTEM_ID)
    parser.add_argument("--component", type=int, default=component_id)
    parser.add_argument("--key", help="signing key file (32 raw bytes or 64 hex characters)")
    parser.add_argument("--link-id", type=int, default=0, help="signing link id")
    parser.add_argument("--no-heartbeat", action="store_true",
                        help=f"do not send the {role} component's 1 Hz HEARTBEAT")


def connect_from_args(args: argparse.Namespace) -> Link:
    """The `Link` the options of `add_link_arguments` name, signed with --key if given. Its
    heartbeats are not started: start them once the components are created, unless
    `args.no_heartbeat`."""
    return connect(args.connect, source_system=args.system, key=args.key,
                   link_id=args.link_id)


def link_summary(args: argparse.Namespace) -> str:
    """Where the options of `add_link_arguments` send, for a closing report:
    "udpout:127.0.0.1:14560 as 1/25, signed"."""
    signed = ", signed" if args.key else ""
    return f"{args.connect} as {args.system}/{args.component}{signed}"
