"""A robot's word that it has answered a block: the ``ready`` message.

A fleet answers each block together (bids, bundles, offers, agreements: one answer or
none from each robot), and the proposer of the next block waits for the answers to end
(``chain.engine``: a quiet time with no new transaction, at most a batch time), so that
one block holds them all: every block costs every peer a verification, and on a bundles
chain a block cut before the last answers moves the market once more. But it cannot know
who will answer and who has nothing to say, so every block used to end with the quiet
time, with nothing left to come (at 35 robots, 72 ms of every 300 ms round).

So a robot that has taken the block at height ``h`` and sent everything it has to say on
it (its allocator has no plan on its way) tells the validators: ``ready`` at ``h``, with
the sequence number of its last transaction, signed with its key. Once every robot of
the chain that is in sight has said so, and the proposer holds each one's transactions
up to the number it gave and nothing else (a transaction no robot named, such as the
organisation's, may be the first of a burst), the next block is cut at once. A robot
that does not say so (an older daemon, one still catching up, one that crashed while
still in sight) leaves the block to the quiet time, as before. A lie costs only time: a
robot that says it is ready before its answer is sent finds that answer in the block
after, and a word in another's name does not verify under that robot's key. Nothing in
a ``ready`` reaches the chain: it is timing, never state.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from chain.crypto import Signer, verify
from chain.encoding import TAG_READY, encode, sign_input
from chain.exceptions import EncodingError
from chain.model import KIND_ROBOT, ChainState, is_count, is_name


@dataclass(frozen=True, slots=True)
class Ready:
    robot: str
    height: int  # the block it answered
    seq: int  # its last transaction's sequence number (0: none ever)


def ready_bytes(signer: Signer, chain_id: str, height: int, seq: int) -> bytes:
    body = {"chain": chain_id, "height": height, "robot": signer.name, "seq": seq}
    return encode({"ready": body, "signature": signer.sign(sign_input(TAG_READY, body))})


def open_ready(obj: dict[str, Any], state: ChainState) -> Ready:
    """The ``ready`` of a decoded message (``chain.wire``: ``{ready, signature}``) on the
    chain of ``state``, its signature checked against the robot's key there; an
    ``EncodingError`` or ``InvalidSignature`` when it is not one."""
    body = obj["ready"]
    if set(body) != {"chain", "height", "robot", "seq"}:
        raise EncodingError("ready must be {chain, height, robot, seq}")
    height, seq = body["height"], body["seq"]
    if not (is_count(height) and is_count(seq)):
        raise EncodingError("ready: height and seq must be integers from 0")
    robot = body["robot"]
    if not is_name(robot) or body["chain"] != state.chain_id:
        raise EncodingError("ready for another chain, or of no robot")
    member = state.members.get(robot)
    if member is None or member.kind != KIND_ROBOT:
        raise EncodingError(f"ready from {robot}: not a robot of the chain")
    verify(member.key, obj["signature"], sign_input(TAG_READY, body))
    return Ready(robot, height, seq)
