"""Commands that describe what is installed: profiles, show, plugins."""

from __future__ import annotations

import typer
from rich.table import Table

from mpmlctl.cli.app import JSON_OPTION, SET_OPTION, app, command, console, print_json
from mpmlctl.conformance import check_installed
from mpmlctl.errors import PluginError
from mpmlctl.profiles import known_profiles, load_profile, read_toml
from mpmlctl.registry import statuses


@app.command("profiles")
@command
def profiles_command(json_out: bool = JSON_OPTION) -> None:
    """List the profiles on the search path (name, plant, controller, learner, description)."""
    rows = []
    for name, path in known_profiles().items():
        raw = read_toml(path)

        def plugin(section: str, raw: dict[str, object] = raw) -> str:
            value = raw.get(section)
            return str(value.get("plugin", "?")) if isinstance(value, dict) else "-"

        rows.append(
            {
                "name": name,
                "plant": plugin("plant"),
                "controller": plugin("controller"),
                "learner": plugin("learner"),
                "description": str(raw.get("description", "")),
                "path": str(path),
            }
        )
    if json_out:
        print_json(rows)
        return
    table = Table(title="Profiles")
    for column in ("name", "plant", "controller", "learner", "description"):
        table.add_column(column)
    for row in rows:
        table.add_row(row["name"], row["plant"], row["controller"], row["learner"], row["description"])
    console.print(table)


@app.command("show")
@command
def show_command(profile: str, overrides: list[str] = SET_OPTION, json_out: bool = JSON_OPTION) -> None:
    """Print PROFILE resolved: every field with its value, overrides applied."""
    resolved = load_profile(profile, overrides)
    if json_out:
        print_json({"name": resolved.name, "source": resolved.source, **resolved.resolved(keep_none=True)})
        return
    console.print(f"[bold]{resolved.name}[/bold]  ({resolved.source})")
    console.print(resolved.to_toml(), markup=False, highlight=False)
    unset = resolved.unset_keys()
    if unset:  # as TOML comments, so that the output stays a valid profile
        lines = ["# none (TOML has no none: leave the key out to keep it):", *(f"# {key} = none" for key in unset)]
        console.print("\n".join(lines), markup=False, highlight=False)


@app.command("plugins")
@command
def plugins_command(
    strict: bool = typer.Option(False, "--strict", help="Exit with code 2 if any plugin is broken."),
    check: str | None = typer.Option(
        None, "--check", metavar="NAME", help="Run the conformance checks (mpmlctl.conformance) on plugin NAME."
    ),
    json_out: bool = JSON_OPTION,
) -> None:
    """List the registered plugins: group, name, distribution, version, status."""
    if check is not None:
        passed = check_installed(check)
        if json_out:
            print_json([{"plugin": who, "check": "passed"} for who in passed])
        for who in [] if json_out else passed:
            console.print(f"{who}: passes the conformance checks", markup=False, highlight=False)
        return
    rows = statuses()
    if json_out:
        print_json(
            [
                {
                    "group": r.group,
                    "name": r.name,
                    "target": r.target,
                    "distribution": r.distribution,
                    "version": r.version,
                    "status": "ok" if r.ok else "broken",
                    "problem": r.problem,
                }
                for r in rows
            ]
        )
    else:
        table = Table(title="Plugins")
        for column in ("group", "name", "distribution", "version", "status"):
            table.add_column(column)
        for r in rows:
            status = "[green]ok[/green]" if r.ok else f"[red]broken[/red]: {r.problem}"
            table.add_row(r.group, r.name, r.distribution, r.version, status)
        console.print(table)
    broken = [r for r in rows if not r.ok]
    if strict and broken:
        raise PluginError(f"{len(broken)} broken plugin(s): {broken[0].problem}")
