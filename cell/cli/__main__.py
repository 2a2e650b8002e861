"""`python -m cell.cli`: the same as the `rebar-cell` console script."""

from cell.cli import main

main()
