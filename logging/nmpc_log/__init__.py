"""nmpc_log: recording, replay and evaluation of runs (installed from logging/nmpc_log; logging/ is
never a package, so Python's standard `logging` is never shadowed).

- `nmpc-lbf record --out RUN.mcap [--connect EP] [--keys EXPR] [--flush-period S] [--compression C]`
  and `nmpc-lbf record --recover IN OUT`: nmpc_log.recorder, nmpc_log.recovery
- `nmpc-lbf replay RUN.mcap [--connect EP] [--speed X] [--keys EXPR]... [--loop]`: nmpc_log.replay
- `nmpc-lbf report RUN.mcap [--out DIR] [--no-plots]`, `write_report(mcap_path, out_dir) -> dict`:
  nmpc_log.report (metrics in nmpc_log.metrics, plots in nmpc_log.plots, marker geometry in
  nmpc_log.scene)
- The file format (ros2 profile, CDR bytes as received) and the tolerant reader: nmpc_log.mcap_io
"""
