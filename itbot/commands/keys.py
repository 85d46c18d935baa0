"""`itbot keys generate [--dir DIR] [--name NAME]`: CURVE key pairs for a daemon reachable beyond loopback.

Without --name: the daemon's pair (DIR/server.key, DIR/server.key_secret), one client pair
(DIR/client.key, DIR/client.key_secret) and the allow-list DIR/allowed_clients/ holding the
client's public key. With --name NAME: one more client pair DIR/NAME.key(_secret), its public key
added to DIR/allowed_clients/. Secret files are mode 0600; nothing is ever overwritten. The output
says which lines to put in the daemon's configuration and which files a client needs
(docs/RELIABILITY.md, security model).
"""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("keys", help="CURVE keys for the daemon and its clients (zmq.auth certificates)")
    acts = p.add_subparsers(dest="action", metavar="ACTION", required=True, parser_class=type(p))
    g = acts.add_parser("generate", help="server and client key pairs plus the allow-list directory")
    g.add_argument("--dir", default="keys", metavar="DIR", help="where to write the files (default ./keys)")
    g.add_argument("--name", metavar="NAME",
                   help="add one client pair NAME (default: the server pair and a client pair named client)")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    import re
    import shutil
    from pathlib import Path

    from itbot.cli import CliError
    from rtd.security import SecurityError, generate_keys

    name = args.name
    if name is not None and (name == "server" or not re.fullmatch(r"[A-Za-z0-9_.-]{1,64}", name)):
        raise CliError(f"--name {args.name!r}: use 1-64 letters, digits, '_', '.', '-' (not 'server')")
    folder = Path(args.dir)
    allowed = folder / "allowed_clients"
    try:
        if args.name is None:
            server_public, server_secret = generate_keys(folder, "server")
            print(f"server key pair: {server_public}, {server_secret} (secret: mode 0600)")
        client_public, client_secret = generate_keys(folder, args.name or "client")
        allowed.mkdir(exist_ok=True)
        target = allowed / client_public.name
        if target.exists():
            raise SecurityError(f"{target} exists already")
        shutil.copyfile(client_public, target)
    except (SecurityError, OSError) as exc:
        raise CliError(str(exc)) from None
    print(f"client key pair: {client_public}, {client_secret} (secret: mode 0600); allowed: {target}")
    print("daemon configuration ([security] paths are relative to the configuration file):")
    print(f'  [security]\n  server_secret_key = "{(folder / "server.key_secret").resolve()}"\n'
          f'  allowed_clients = "{allowed.resolve()}"')
    print(f"client: itbot hmi --server-key {folder / 'server.key'} --client-key {client_secret} ...")
    return 0
