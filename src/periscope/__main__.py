"""Allow ``python -m periscope``."""

from periscope.cli import main

raise SystemExit(main())
