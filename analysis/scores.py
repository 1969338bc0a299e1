"""Reference scores per game: what human-normalised scores and the literature rows use.

Random and human are the no-op-start scores of the 57 games as the field uses them (Mnih et al.
2015 and Badia et al. 2020; the table DeepMind's DQN Zoo ships in ``dqn_zoo/atari_data.py`` and
rliable's notebooks normalise with): each an average over whole games capped at 108,000 frames
(27,000 agent steps), started with 1-30 no-ops. The DQN figure is Nature DQN's (Mnih et al. 2015,
Extended Data Table 2: no-op starts, epsilon 0.05, 50M agent steps x 4 frames) where the paper
has one (49 of the 57 games). The DER figure is Data-Efficient Rainbow's at the Atari 100k budget
(van Hasselt et al. 2019: 100k agent steps, evaluated with epsilon 0.001), for the 26 games of that
benchmark, as the SPR authors tabulate it (``atari_der_scores`` in mila-iqia/spr's
``src/rlpyt_utils.py``, the figures SPR's paper compares with; rliable's DER rows are its own
re-runs, not these). Keys are ALE ROM names
(``env.game``).
"""

from __future__ import annotations

import math
from typing import NamedTuple


class Reference(NamedTuple):
    random: float
    human: float
    dqn: float | None = None  # Nature DQN's score, where Mnih et al. 2015 report one
    der_100k: float | None = None  # Data-Efficient Rainbow at 100k agent steps (Atari 100k games)


REFERENCE = {
    "alien": Reference(227.8, 7127.7, 3069),
    "amidar": Reference(5.8, 1719.5, 739.5),
    "assault": Reference(222.4, 742.0, 3359),
    "asterix": Reference(210.0, 8503.3, 6012),
    "asteroids": Reference(719.1, 47388.7, 1629),
    "atlantis": Reference(12850.0, 29028.1, 85641),
    "bank_heist": Reference(14.2, 753.1, 429.7),
    "battle_zone": Reference(2360.0, 37187.5, 26300),
    "beam_rider": Reference(363.9, 16926.5, 6846),
    "berzerk": Reference(123.7, 2630.4),
    "bowling": Reference(23.1, 160.7, 42.4),
    "boxing": Reference(0.1, 12.1, 71.8),
    "breakout": Reference(1.7, 30.5, 401.2),
    "centipede": Reference(2090.9, 12017.0, 8309),
    "chopper_command": Reference(811.0, 7387.8, 6687),
    "crazy_climber": Reference(10780.5, 35829.4, 114103),
    "defender": Reference(2874.5, 18688.9),
    "demon_attack": Reference(152.1, 1971.0, 9711),
    "double_dunk": Reference(-18.6, -16.4, -18.1),
    "enduro": Reference(0.0, 860.5, 301.8),
    "fishing_derby": Reference(-91.7, -38.7, -0.8),
    "freeway": Reference(0.0, 29.6, 30.3),
    "frostbite": Reference(65.2, 4334.7, 328.3),
    "gopher": Reference(257.6, 2412.5, 8520),
    "gravitar": Reference(173.0, 3351.4, 306.7),
    "hero": Reference(1027.0, 30826.4, 19950),
    "ice_hockey": Reference(-11.2, 0.9, -1.6),
    "jamesbond": Reference(29.0, 302.8, 576.7),
    "kangaroo": Reference(52.0, 3035.0, 6740),
    "krull": Reference(1598.0, 2665.5, 3805),
    "kung_fu_master": Reference(258.5, 22736.3, 23270),
    "montezuma_revenge": Reference(0.0, 4753.3, 0),
    "ms_pacman": Reference(307.3, 6951.6, 2311),
    "name_this_game": Reference(2292.3, 8049.0, 7257),
    "phoenix": Reference(761.4, 7242.6),
    "pitfall": Reference(-229.4, 6463.7),
    "pong": Reference(-20.7, 14.6, 18.9),
    "private_eye": Reference(24.9, 69571.3, 1788),
    "qbert": Reference(163.9, 13455.0, 10596),
    "riverraid": Reference(1338.5, 17118.0, 8316),
    "road_runner": Reference(11.5, 7845.0, 18257),
    "robotank": Reference(2.2, 11.9, 51.6),
    "seaquest": Reference(68.4, 42054.7, 5286),
    "skiing": Reference(-17098.1, -4336.9),
    "solaris": Reference(1236.3, 12326.7),
    "space_invaders": Reference(148.0, 1668.7, 1976),
    "star_gunner": Reference(664.0, 10250.0, 57997),
    "surround": Reference(-10.0, 6.5),
    "tennis": Reference(-23.8, -8.3, -2.5),
    "time_pilot": Reference(3568.0, 5229.2, 5947),
    "tutankham": Reference(11.4, 167.6, 186.7),
    "up_n_down": Reference(533.4, 11693.2, 8456),
    "venture": Reference(0.0, 1187.5, 380.0),
    "video_pinball": Reference(16256.9, 17667.9, 42684),
    "wizard_of_wor": Reference(563.5, 4756.5, 3393),
    "yars_revenge": Reference(3092.9, 54576.9),
    "zaxxon": Reference(32.5, 9173.3, 4977),
}

# Data-Efficient Rainbow at 100k agent steps (van Hasselt et al. 2019), the Atari 100k games only
DER_100K = {
    "alien": 739.9, "amidar": 188.6, "assault": 431.2, "asterix": 470.8, "bank_heist": 51.0,
    "battle_zone": 10124.6, "boxing": 0.2, "breakout": 1.9, "chopper_command": 861.8,
    "crazy_climber": 16185.3, "demon_attack": 508.0, "freeway": 27.9, "frostbite": 866.8,
    "gopher": 349.5, "hero": 6857.0, "jamesbond": 301.6, "kangaroo": 779.3, "krull": 2851.5,
    "kung_fu_master": 14346.1, "ms_pacman": 1204.1, "pong": -19.3, "private_eye": 97.8,
    "qbert": 1152.9, "road_runner": 9600.0, "seaquest": 354.1, "up_n_down": 2877.4,
}  # fmt: skip
REFERENCE.update({game: REFERENCE[game]._replace(der_100k=score) for game, score in DER_100K.items()})


def reference(game: str) -> Reference | None:
    """The game's reference scores, or None for a game outside Atari-57 (or CartPole)."""
    return REFERENCE.get(game)


def human_normalized(score: float, game: str = "breakout") -> float:
    """(score - random) / (human - random) of ``game``; NaN where it has no reference scores."""
    ref = REFERENCE.get(game)
    if ref is None:
        return math.nan
    return (score - ref.random) / (ref.human - ref.random)
