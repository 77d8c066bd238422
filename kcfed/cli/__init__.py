"""What the command-line tools share, and ``kcfed-router``.

:mod:`kcfed.cli.common`: logging set-up, ``key=value`` options, one-line errors, signals and
exit codes. :mod:`kcfed.cli.security`: the TLS, mTLS, user/password and ACL options.
:mod:`kcfed.cli.router`: ``kcfed-router`` (the router itself is :mod:`kcfed.protocol.router`).
Each package's own command lives with it: ``kcfed-server`` in :mod:`kcfed.server.cli`,
``kcfed-client`` in :mod:`kcfed.client.cli`, ``kcfed-sim`` in :mod:`kcfed.sim.cli` and
``kcfed-experiment`` in :mod:`kcfed.experiments.cli`. Nothing here imports zenoh until a command
runs.
"""
