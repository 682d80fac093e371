"""`weaksight up`: the services of a launch file as OS processes (weaksight/launcher.py), shown live."""

from __future__ import annotations

import shlex
import signal
import threading
from pathlib import Path
from typing import Annotated

import typer
from rich.live import Live

from common.cli import ConnectOpt, ListenOpt, ModeOpt, NoMcastOpt
from weaksight.ops.common import console, err_console


def register(app: typer.Typer) -> None:
    @app.command("up")
    def up_cmd(
        launch_file: Annotated[Path, typer.Argument(help="launch file, e.g. deploy/local.toml")],
        connect: ConnectOpt = None,
        listen: ListenOpt = None,
        mode: ModeOpt = None,
        no_multicast: NoMcastOpt = False,
        run_dir: Annotated[Path | None, typer.Option("--run-dir", help="where child logs go")] = None,
        only: Annotated[list[str] | None, typer.Option("--only", help="start only these services")] = None,
        no_router: Annotated[
            bool, typer.Option("--no-router", help="do not start the launch file's router")
        ] = False,
        dry_run: Annotated[bool, typer.Option("--dry-run", help="print the commands and exit")] = False,
    ) -> None:
        """Start the services of a launch file as OS processes, show them live, restart crashed ones."""
        from weaksight.launcher import Launcher, LaunchError, launcher_table

        try:
            launcher = Launcher.from_file(
                launch_file,
                run_dir=run_dir,
                only=[n for item in only for n in item.split(",") if n] if only else None,
                router=not no_router,
                bus_flags={"connect": connect, "listen": listen, "mode": mode, "no_multicast": no_multicast},
            )
        except LaunchError as e:
            err_console.print(f"[red]up: {e}[/red]")
            raise typer.Exit(2) from None
        if dry_run:
            for c in launcher.children:
                env = " ".join(f"{k}={v}" for k, v in c.spec.env.items())
                console.print(f"[bold]{c.spec.name}[/bold] (restart={c.spec.restart}) {env}", highlight=False)
                console.print(
                    "  " + shlex.join(c.spec.command), markup=False, highlight=False, soft_wrap=True
                )
            return
        stop = threading.Event()
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
        # also when started in the background by a non-interactive shell, which starts it with SIGINT ignored
        signal.signal(signal.SIGINT, lambda *_: stop.set())
        console.print(f"logs in {launcher.run_dir}")
        try:
            launcher.start()
            caption = f"logs in {launcher.run_dir}; Ctrl-C stops everything"
            with Live(
                launcher_table(launcher.state(), caption), console=console, refresh_per_second=2
            ) as live:
                while not stop.wait(0.5):
                    live.update(launcher_table(launcher.state(), caption))
        except KeyboardInterrupt:
            pass
        except LaunchError as e:
            err_console.print(f"[red]up: {e}[/red]")
        finally:
            console.print("stopping...")
            launcher.stop()
            console.print(launcher_table(launcher.state()))
