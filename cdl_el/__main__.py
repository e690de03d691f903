"""``python -m cdl_el`` runs the command line (same as ``cdl-el``)."""

from cdl_el.app.cli import entry

entry()
