"""What the command-line tools share, and ``kcfed-router``.

:mod:`kcfed.cli.common`: logging set-up, ``key=value`` options, one-line errors, signals and
exit codes. :mod:`kcfed.cli.network`: the network flags of the server, client and router
(endpoints, mode, config, lease, TLS, mTLS, user/password, ACL) and the session arguments they
make. :mod:`kcfed.cli.router`: ``kcfed-router`` (the router itself is
:mod:`kcfed.protocol.router`).
Each package's own command lives with it: ``kcfed-server`` in :mod:`kcfed.server.cli`,
``kcfed-client`` in :mod:`kcfed.client.cli`, ``kcfed-sim`` in :mod:`kcfed.sim.cli` and
``kcfed-experiment`` in :mod:`kcfed.experiments.cli`. Nothing here imports zenoh until a command
runs.
"""
