"""Which edges enter and leave which junction, from which arm, in a family's network.

The junction events (:mod:`bridge.events.junction`) reason in arms (W, E, N, S):
a turn is left or right from the arm a vehicle comes from to the arm it takes,
the foe comes from a crossing arm, the minor road is N-S. The intersection has
one junction ``C`` with edges ``<arm>_in`` / ``<arm>_out``; the city has a grid
of junctions whose edge ids name their position (``sumo_scenarios.city``).
This module answers the same questions for both, so the events need not know
which network they are in.
"""

from __future__ import annotations

from collections.abc import Mapping

from sumo_scenarios import city

ARMS = ("W", "E", "N", "S")


class Approaches:
    """Junctions of a network with their control and approach edges, by arm."""

    def __init__(self, family: str, params: Mapping[str, object]) -> None:
        self.family = family
        #: junction id -> control ("priority" or "signal"); roundabouts are left out
        self.control: dict[str, str] = {}
        #: junction id -> {arm: edge entering it}
        self.entering: dict[str, dict[str, str]] = {}
        self._in: dict[str, tuple[str, str]] = {}
        self._out: dict[str, tuple[str, str]] = {}
        if family == "city":
            self._city(params)
        else:
            arms = ARMS if int(params.get("arms", 4)) == 4 else ARMS[:3]  # type: ignore[arg-type]
            self.control["C"] = str(params.get("control", "priority"))
            self.entering["C"] = {a: f"{a}_in" for a in arms}
            self._out.update({f"{a}_out": ("C", a) for a in arms})
        for j, edges in self.entering.items():
            self._in.update({e: (j, a) for a, e in edges.items()})

    def _city(self, params: Mapping[str, object]) -> None:
        for (i, j), c in city.layout(params).items():
            if c == "roundabout":
                continue
            jid = city.junction_id(i, j)
            self.control[jid] = c
            self.entering[jid] = city.in_edges(params, i, j)
            self._out.update({f"e{i}_{j}_{a}": (jid, a) for a in ARMS})

    def arm_in(self, edge: str) -> tuple[str, str] | None:
        """(junction, arm) that ``edge`` enters, or None if it enters none of them."""
        return self._in.get(edge)

    def arm_out(self, edge: str) -> tuple[str, str] | None:
        """(junction, arm) that ``edge`` leaves by, or None."""
        return self._out.get(edge)

    def in_edges(self, controls: tuple[str, ...] = ("priority", "signal")) -> list[str]:
        """Every edge entering a junction with one of ``controls``, in a fixed order."""
        return [
            e
            for j, edges in self.entering.items()
            if self.control[j] in controls
            for e in edges.values()
        ]

    def has(self, control: str) -> bool:
        return control in self.control.values()
