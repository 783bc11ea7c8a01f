"""Stage-1 studies: the session store, the payout ledger, collection, replay and export, the
LSL mirror, and what a study adds to a live session (``online.py``).

May import the shared plumbing at ``app/`` top level, ``app.live``, ``app.bridges`` and the
domain packages; never ``app.offline`` nor a command.
"""
