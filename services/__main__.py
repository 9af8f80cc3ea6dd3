"""``python -m services``: the embedded default pipeline (see services/launcher.py)."""
from services.launcher import main

raise SystemExit(main())
