"""``python -m cdl_el`` runs the command line (same as ``cdl-el``)."""

from .cli import main

raise SystemExit(main())
