"""Flotilla's allocation mechanism (paper section 3.4), pure: no clock, IO or asyncio.

``utility`` says what a leaf is worth to a robot, ``market`` is the robot's side of the
auction (bid, withdraw when outbid, re-bid, agree) as a sans-IO state machine, and
``allocation`` is the winner determination that every peer computes from its own chain.
"""
