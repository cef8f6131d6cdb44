"""The features extractors of ``policy="CnnPolicy"`` (:class:`~sb3_deco.common.agent.policies.DecoCnnPolicy`).

SB3's ``NatureCNN`` flattens whatever grid its convolutions leave: 7×7 on the 84×84 Atari frames it was designed
for, 53×11 on a 457×120 view (PettingZoo's pistonball), whose linear layer then holds 19 million parameters, and
a team holds one per agent. :class:`PooledNatureCNN` pools that grid down to the Atari recipe's 7×7 first, so that
its linear layer has the recipe's size whatever the image; on images whose grid is at most 7×7 it is ``NatureCNN``.
"""

from __future__ import annotations

import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

#: The grid NatureCNN's convolutions leave on SB3's 84×84 Atari frames, which :class:`PooledNatureCNN` pools to.
ATARI_GRID = (7, 7)


class PooledNatureCNN(BaseFeaturesExtractor):
    """
    SB3's ``NatureCNN`` (three convolutions, 8×8 stride 4, 4×4 stride 2, 3×3 stride 1, then a linear layer), with
    the convolutions' output average-pooled to at most :data:`ATARI_GRID` before it is flattened. Where the grid
    is no larger (84×84 images) there is no pooling, and the layers, their initial weights and outputs are
    ``NatureCNN``'s.

    :param observation_space: a channel-first image Box of at least 36×36 pixels
    :param features_dim: size of the output features (``NatureCNN``'s 512 by default)
    """

    def __init__(self, observation_space: spaces.Box, features_dim: int = 512):
        super().__init__(observation_space, features_dim)
        channels = observation_space.shape[0]
        convolutions = nn.Sequential(
            nn.Conv2d(channels, 32, kernel_size=8, stride=4, padding=0),
            nn.ReLU(),
            nn.Conv2d(32, 64, kernel_size=4, stride=2, padding=0),
            nn.ReLU(),
            nn.Conv2d(64, 64, kernel_size=3, stride=1, padding=0),
            nn.ReLU(),
        )
        with th.no_grad():
            height, width = convolutions(th.zeros(1, *observation_space.shape)).shape[2:]
        grid = (min(height, ATARI_GRID[0]), min(width, ATARI_GRID[1]))
        pooling = [] if grid == (height, width) else [nn.AdaptiveAvgPool2d(grid)]
        self.cnn = nn.Sequential(*convolutions, *pooling, nn.Flatten())
        self.linear = nn.Sequential(nn.Linear(64 * grid[0] * grid[1], features_dim), nn.ReLU())

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return self.linear(self.cnn(observations))


class SmallCNN(BaseFeaturesExtractor):
    """
    A CNN for small channel-first images, where SB3's ``NatureCNN`` (8×8 stride-4 first layer) needs at least
    36×36 pixels: two 3×3 convolutions (the second with stride 2), then a linear layer.

    :param observation_space: a channel-first image Box
    :param features_dim: size of the output features
    """

    def __init__(self, observation_space: spaces.Box, features_dim: int = 128):
        super().__init__(observation_space, features_dim)
        channels = observation_space.shape[0]
        self.cnn = nn.Sequential(
            nn.Conv2d(channels, 16, kernel_size=3, stride=1, padding=1),
            nn.ReLU(),
            nn.Conv2d(16, 32, kernel_size=3, stride=2, padding=1),
            nn.ReLU(),
            nn.Flatten(),
        )
        with th.no_grad():
            n_flat = self.cnn(th.zeros(1, *observation_space.shape)).shape[1]
        self.linear = nn.Sequential(nn.Linear(n_flat, features_dim), nn.ReLU())

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return self.linear(self.cnn(observations))
