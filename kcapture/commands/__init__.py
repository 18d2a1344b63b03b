"""One module per `kcapture` subcommand (see kcapture/cli.py)."""
