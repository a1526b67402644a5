"""NMPC-LBF fleet: shared contract (wire) and the `nmpc-lbf` command line."""
