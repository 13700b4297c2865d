"""`python -m pnoise_cli` runs the pnoise command line."""

from pnoise_cli.cli.app import main

main()
