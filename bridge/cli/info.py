"""``risknet scenarios`` and ``risknet measures``: what can be run and what is scored."""

from __future__ import annotations

import argparse
import json
import sys

from bridge.cli.common import make_console


# -- scenarios ---------------------------------------------------------------
def cmd_scenarios(args: argparse.Namespace) -> int:
    import sumo_scenarios
    from bridge.events import catalogue

    if args.json:
        out = {
            name: {
                "description": fam.description,
                "params": {p.name: p.to_dict() for p in fam.params},
                "events": {
                    kind: entry for kind, entry in catalogue().items() if name in entry["families"]
                },
            }
            for name, fam in sumo_scenarios.FAMILIES.items()
        }
        print(json.dumps(out, indent=2))
        return 0
    from rich.table import Table

    console = make_console(sys.stdout)
    for name, fam in sumo_scenarios.FAMILIES.items():
        table = Table(title=f"[bold]{name}[/bold]: {fam.description}", title_justify="left")
        for col in ("parameter", "type", "default", "allowed", "meaning"):
            table.add_column(col)
        for p in fam.params:
            if p.choices:
                allowed = ", ".join(map(str, p.choices))
            elif p.minimum is not None or p.maximum is not None:
                low = "" if p.minimum is None else p.minimum
                high = "" if p.maximum is None else p.maximum
                allowed = f"{low}..{high}"
            else:
                allowed = ""
            table.add_row(p.name, p.kind.__name__, str(p.default), allowed, p.help)
        console.print(table)
    console.print("Set a parameter with: risknet run FAMILY --param NAME=VALUE")
    _print_event_kinds(console)
    return 0


def _print_event_kinds(console) -> None:
    from rich.table import Table

    from bridge.events import KINDS

    table = Table(
        title="[bold]event kinds[/bold] (risknet run FAMILY --event KIND[:P=V,...])",
        title_justify="left",
    )
    for col in ("event", "fits", "parameter", "type", "default", "allowed", "meaning"):
        table.add_column(col)
    for kind in KINDS.values():
        fits = ", ".join(kind.families)
        if kind.name == "red_light_run":
            fits += " (control=signal)"
        for k, p in enumerate(kind.params):
            if p.choices:
                allowed = ", ".join(map(str, p.choices))
            elif p.kind is bool:
                allowed = "true, false"
            elif p.kind is str:  # a name (cut_in's target vehicle)
                allowed = "any"
            else:
                allowed = f"{p.minimum:g}..{p.maximum:g}"
            first = k == 0
            table.add_row(
                kind.name if first else "",
                fits if first else "",
                p.name,
                p.kind.__name__,
                str(p.default),
                allowed,
                p.help,
            )
        table.add_section()
    console.print(table)


# -- measures ----------------------------------------------------------------
def _direction(column) -> str:
    if column.higher_is_riskier is None:
        return "part/context"
    return "higher = riskier" if column.higher_is_riskier else "lower = riskier"


def cmd_measures(args: argparse.Namespace) -> int:
    from risknet.config import EngineConfig
    from risknet.measures import MEASURES

    engine = EngineConfig().to_dict()
    if args.json:
        out = {
            "columns": {
                c.name: {
                    "measure": m.name,
                    "unit": c.unit,
                    "higher_is_riskier": c.higher_is_riskier,
                    "description": c.description,
                }
                for m in MEASURES.values()
                for c in m.columns
            },
            "parameters": engine,
        }
        print(json.dumps(out, indent=2))
        return 0
    from rich.table import Table

    console = make_console(sys.stdout)
    table = Table(title="Measures (columns of the pairs table)", title_justify="left")
    for col in ("column", "measure", "unit", "direction", "meaning"):
        table.add_column(col)
    for m in MEASURES.values():
        for c in m.columns:
            table.add_row(c.name, m.name, c.unit, _direction(c), c.description)
    console.print(table)
    params = Table(
        title="Engine parameters (--config FILE.toml or --set SECTION.KEY=VALUE)",
        title_justify="left",
    )
    for col in ("section", "key", "default"):
        params.add_column(col)
    for section, values in engine.items():
        for key, value in values.items():
            params.add_row(section, key, json.dumps(value))
    console.print(params)
    return 0
