"""How parameter vectors travel between neighbouring agents.

The consensus step (line 14 of Alg. 1 and 2 of the paper) only needs each agent to send its
vector to its neighbours and receive theirs. Keeping the interface that narrow lets a
``torch.distributed`` implementation replace :class:`InProcessCommunicator` without touching
:class:`~sb3_deco.common.consensus.manager.ConsensusManager`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import torch as th


class Communicator(ABC):
    """Point-to-point messages between agents, addressed by agent index."""

    @abstractmethod
    def send(self, src: int, dst: int, tensor: th.Tensor) -> None:
        """
        Send ``tensor`` from agent ``src`` to agent ``dst``.

        :param src: index of the sending agent
        :param dst: index of the receiving agent
        :param tensor: the message (a 1-D parameter vector)
        """

    @abstractmethod
    def recv(self, dst: int, src: int) -> th.Tensor:
        """
        Receive at agent ``dst`` the message that ``src`` sent to it.

        :param dst: index of the receiving agent
        :param src: index of the sending agent
        :return: the message
        """


class InProcessCommunicator(Communicator):
    """All agents live in one process: a message is a cloned tensor in a mailbox."""

    def __init__(self) -> None:
        self._mailbox: dict[tuple[int, int], th.Tensor] = {}
        #: Number of messages sent so far, for tests and accounting.
        self.messages_sent = 0

    def send(self, src: int, dst: int, tensor: th.Tensor) -> None:
        # Clone so that the receiver never aliases the sender's live parameters.
        self._mailbox[(src, dst)] = tensor.detach().clone()
        self.messages_sent += 1

    def recv(self, dst: int, src: int) -> th.Tensor:
        try:
            return self._mailbox.pop((src, dst))
        except KeyError as exc:
            raise RuntimeError(f"agent {dst} expected a message from agent {src}, but none was sent") from exc
