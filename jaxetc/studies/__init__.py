"""Studies built on the design front end and the simulator, as library functions (the command line is in
`jaxetc.cli`): `tune` (the trigger of (8) chosen by measurement), `sweep` (the weights of (19)/(21)
measured), `compare` (rules on common random numbers), `optimize` (a design search with the simulator in the
loop, Optuna), `reproduce` (the paper's example end to end), `bench` (against the peers in `peers`), `cluster`
(Dask)."""
