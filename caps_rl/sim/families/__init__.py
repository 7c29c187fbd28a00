"""The scenario families' builders, one module per group of highway-env maps (registered in
`caps_rl.sim.scenarios`): highway (highway-v0), ramps (merge-v0, exit-v0), junctions
(roundabout-v0, intersection-v0)."""
