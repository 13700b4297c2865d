"""`python -m pnoise_cli` runs the pnoise command line."""

from pnoise_cli.cli import main

main()
