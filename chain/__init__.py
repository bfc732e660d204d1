"""Flotilla's ledger and blockchain controller (paper section 3.3).

Pure rules live in ``encoding``, ``crypto``, ``model``, ``rules`` and ``terms``: no clock,
randomness, IO or asyncio. The shell (``store``, ``transport``, ``node``, ``api``) wires
them to SQLite, Zenoh and HTTP.
"""
