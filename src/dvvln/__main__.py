"""``python -m dvvln``: the command line without an installed entry point (e.g. with
``PYTHONPATH=src`` on a machine where the package is not installed)."""

from dvvln.cli import main

main()
