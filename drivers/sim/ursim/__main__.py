"""`python -m drivers.sim.ursim`: run the UR controller emulator (what `URSimProcess` starts)."""

from drivers.sim.ursim.process import main

raise SystemExit(main())
