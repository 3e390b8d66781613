"""The `refit` command line. Each command group lives in its own module and registers itself.

Heavy libraries (torch, mujoco, the web stack) are imported inside the commands that need them,
so `refit --help` and `refit etcl` start fast.
"""

from __future__ import annotations

import typer

from app.cli import (artefact_cmds, geometry_cmds, learning_cmds, robustness_cmds, schedule_cmds, service_cmds, sim_cmds,
                     store_cmds, worker_cmds)

app = typer.Typer(
    name="refit",
    help="Reconfigure force-guided peg-in-hole controllers for new part geometries (ETCL + WDPD).",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)

for module in (geometry_cmds, sim_cmds, learning_cmds, schedule_cmds, service_cmds, store_cmds, worker_cmds, artefact_cmds,
               robustness_cmds):
    module.register(app)


def main() -> None:
    app()
