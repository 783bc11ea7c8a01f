"""The sub-commands of ``empathic``: one module per command (or family of commands).

Each module has ``register(subparsers)``, which adds its parsers, and thin run functions:
parse the options, call the library, report. Commands may import the shared plumbing at
``app/`` top level (``argtypes``, ``errors``, ``outputs``, ``plots``), ``app.live``,
``app.study``, ``app.bridges``, ``app.offline`` and the domain packages (``robotaxi``,
``reaction``, ``belief``); never another command, and nothing imports a command but
``app.cli``, which registers them all.
"""
