"""The ``hemosuction`` command line and what it writes: one ``*_cli`` module a subcommand (flags, progress bars,
files), rerun recordings (``viewer``), output files (``outputs``), experiments and sweeps (``experiment``), plots,
benchmarks, robot frames and blood volume. The work itself is done by ``hemosuction.mpc`` (``Episode``,
``ClosedLoop``) and the packages below it."""
