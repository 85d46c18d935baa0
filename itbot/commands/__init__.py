"""One module per `itbot` subcommand; each imports only argparse at top level (see itbot.cli)."""
