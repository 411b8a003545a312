"""``python -m bellowpair.cli``: the console script (for child processes of this Python)."""

from bellowpair.cli import main

raise SystemExit(main())
