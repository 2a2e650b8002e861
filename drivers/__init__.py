"""Hardware behind one interface per device role; `drivers.sim` holds the simulated twins
and the synthetic RGB-D scene renderer."""
