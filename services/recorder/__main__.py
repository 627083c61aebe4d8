"""`python -m services.recorder ...` is the `recorder` command (see services/recorder/cli.py)."""

from services.recorder.cli import main

raise SystemExit(main())
