"""``swarm keys init DIR``: the keys of a secure swarm (docs/security.md)."""

from __future__ import annotations

import argparse
import sys

from swarm.launch.common import EXIT_OK, int_at_least

__all__ = ["add_keys_subcommands", "cmd_keys_init"]


def cmd_keys_init(args: argparse.Namespace) -> int:
    from swarm.net.security import ROLES, create_key_dir

    kd = create_key_dir(args.dir, robots=args.robots, hubs=args.hubs,
                        addresses=args.address or [], days=args.days, force=args.force)
    hubs = ", ".join(f"hub-{k}" for k in range(kd.hubs))
    print(f"made the keys of a swarm in {kd.path}: a CA (ca.crt, ca.key), and a certificate "
          f"and key for {hubs} (valid for {', '.join(kd.addresses)}), robot-0.."
          f"robot-{kd.robots - 1}, {', '.join(ROLES)}", file=sys.stderr)
    print(f"key files are readable by their owner only. Each machine needs ca.crt and the "
          f"pairs of the processes it runs; ca.key only signs, keep it here. Run: swarm "
          f"launch --secure {kd.path}", file=sys.stderr)
    return EXIT_OK


def add_keys_subcommands(sub: argparse._SubParsersAction) -> None:
    """Register ``swarm keys init`` on the ``swarm`` parser."""
    p = sub.add_parser("keys", help="make the keys of a secure swarm (swarm keys init DIR)",
                       description="The certificates of a secure swarm (docs/security.md).")
    ks = p.add_subparsers(dest="keys_command", metavar="COMMAND", parser_class=type(p))
    i = ks.add_parser("init", help="make a CA and a certificate for every identity",
                      description="Make DIR with a CA (ca.crt, ca.key) and, signed by it, a "
                                  "certificate and key for each hub (hub-K), each robot "
                                  "(robot-ID), the observer, the supervisor, the recorder "
                                  "and the launcher, and the manifest swarm-keys.json. Key "
                                  "files are created readable by their owner only (0600, "
                                  "the directory 0700).")
    i.add_argument("dir", metavar="DIR", help="the directory to make")
    i.add_argument("--robots", type=int_at_least(1), default=100, metavar="N",
                   help="robots 0..N-1 get an identity (default 100)")
    i.add_argument("--hubs", type=int_at_least(1), default=1, metavar="H",
                   help="hubs hub-0..hub-(H-1), one per machine (default 1)")
    i.add_argument("--address", action="append", metavar="ADDR",
                   help="an address (IP or DNS name) clients use to reach a hub, besides "
                        "127.0.0.1 and localhost: the hubs' certificates are valid for "
                        "them (repeatable)")
    i.add_argument("--days", type=int_at_least(1), default=365,
                   help="how long the certificates are valid (default 365)")
    i.add_argument("--force", action="store_true",
                   help="replace the keys of a directory that has some")
    i.set_defaults(func=cmd_keys_init)
    p.set_defaults(func=lambda _a: (p.print_help(), 2)[1])
