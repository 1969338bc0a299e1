"""What each Atari game the installed ALE ships looks like to an agent: its minimal action set,
its lives, whether it needs FIRE to start, and the actions our agents choose among.

Read from ALE itself (``ALEInterface.getMinimalActionSet()`` and ``lives()`` after loading the
ROM), once per game and process, so a new ale-py release with other ROMs needs no table here.
"""

from __future__ import annotations

import difflib
import functools
import re
from dataclasses import dataclass

DEFAULT_GAME = "breakout"
# Breakout's minimal set in ALE's order; the paper's RAM agent plays it without FIRE (it is
# pressed for it after each lost life), and the image agent plays all four
BREAKOUT_ACTIONS = ("NOOP", "FIRE", "RIGHT", "LEFT")
FIRE = 1  # the index of FIRE in a minimal set that needs it (the fire-reset rule below)
_ROM_NAME = re.compile(r"[a-z0-9_]{1,40}")


@dataclass(frozen=True)
class Game:
    """One game's facts, as ALE reports them."""

    name: str
    action_names: tuple[str, ...]  # the minimal action set, in ALE's order
    lives: int  # at the start of a game; 0 for games without lives (pong, freeway, boxing, ...)

    @property
    def needs_fire(self) -> bool:
        """The fire-reset rule the field's wrappers use (baselines' FireResetEnv, Dopamine, SB3):
        the game's action 1 is FIRE and it has at least 3 actions. Breakout, Space Invaders,
        Beam Rider and Pong pass it; Freeway (NOOP UP DOWN) and Ms. Pac-Man (no FIRE) do not."""
        return len(self.action_names) >= 3 and self.action_names[FIRE] == "FIRE"

    @property
    def has_lives(self) -> bool:
        """A training episode ends at a lost life only in games with lives; the others end at
        game over."""
        return self.lives > 0

    def agent_actions(self, observation: str) -> tuple[int, ...]:
        """The minimal-set indices an agent of ``observation`` chooses among: the whole set,
        except Breakout's RAM agent (the paper's), which has no FIRE and is served for."""
        if self.name == DEFAULT_GAME and observation == "ram":
            return tuple(i for i, a in enumerate(self.action_names) if a != "FIRE")
        return tuple(range(len(self.action_names)))

    def agent_action_names(self, observation: str) -> tuple[str, ...]:
        """The agent's action i by name (plots, videos and the report label actions with it)."""
        return tuple(self.action_names[i] for i in self.agent_actions(observation))


# ROMs ale-py ships (0.12) that it cannot play for one agent: their loadROM ends the whole
# process from C ("Attempt to wrap ROM ... failed", exit 1), with no exception to catch, so a
# job would die before its first step, unrecorded. Multi-player cartridges (PettingZoo's).
UNPLAYABLE = ("combat", "joust", "maze_craze", "warlords")


@functools.lru_cache(maxsize=1)
def known_games() -> tuple[str, ...]:
    """Every ROM the installed ale-py ships and can play, by its ALE name (``space_invaders``)."""
    from ale_py import roms

    return tuple(sorted(set(roms.get_all_rom_ids()) - set(UNPLAYABLE)))


def unknown_game_message(name: str) -> str | None:
    """Why ``name`` is no game of this ALE (naming the closest ones), or None where it is one."""
    games = known_games()
    if name in games:
        return None
    if name in UNPLAYABLE:
        return (
            "a multi-player ROM the installed ALE ships but cannot load for one agent (its loader "
            f"ends the process); the {len(games)} playable ones include {', '.join(games[:5])}, ..."
        )
    close = difflib.get_close_matches(
        name.lower().replace("-", "_").replace(" ", "_"), games, n=5, cutoff=0.5
    )
    hint = f"closest: {', '.join(close)}" if close else f"for example {', '.join(games[:5])}, ..."
    return f"no such game in the installed ALE ({len(games)} ROMs, by their ALE names; {hint})"


@functools.cache
def game(name: str) -> Game:
    """The facts of ``name`` (an ALE ROM name), read from the emulator once per process."""
    why = unknown_game_message(name) if _ROM_NAME.fullmatch(name) else "not an ALE ROM name"
    if why is not None:
        raise ValueError(f"env.game {name!r}: {why}")
    import ale_py
    from ale_py import roms

    ale_py.ALEInterface.setLoggerMode(ale_py.LoggerMode.Error)
    ale = ale_py.ALEInterface()
    ale.loadROM(roms.get_rom_path(name))
    names = tuple(a.name for a in ale.getMinimalActionSet())
    if name == DEFAULT_GAME and names != BREAKOUT_ACTIONS:
        raise RuntimeError(f"Breakout's minimal action set is {names}, expected {BREAKOUT_ACTIONS}")
    return Game(name=name, action_names=names, lives=int(ale.lives()))
