"""The empathic application: the ``empathic`` command and the wiring between the domain
packages (robotaxi, reaction, belief), which never import it.

Its layers, each in a folder whose ``__init__`` says what lives there and what it may import
(docs/architecture.md; ``tests/test_architecture.py`` checks them):

- ``app.cli``: the entry point; registers every command.
- ``app.commands``: one thin module per command (parse, call, report).
- ``app.study``: stage-1 studies (store, payout, collection, export, replay, LSL).
- ``app.offline``: from a dataset to a trained, evaluated mapping.
- ``app.live``: the live session (protocol, bus, nodes, session, recorder).
- ``app.bridges``: the bridges between the domain packages.
- shared plumbing at this level: ``argtypes`` (the parser class, option types, the
  ``--source`` grammar), ``errors``, ``outputs``, ``plots``; they import only one another.
"""
