"""One campaign run again, by hand: the `tt1d simulate` configuration of a campaign
(``DIR/simulate.yaml``: the whole configuration of its runs and its simulation section)
and the command line that repeats a run from it, bit for bit (offline transport)."""

from __future__ import annotations

import shlex


def simulate_config(settings: dict) -> dict:
    """The application configuration `tt1d simulate --config` reads for these settings
    (`spec.CampaignSpec.settings`); the per-run axes are its flags."""
    return {**settings["config"], "simulation": settings["simulation"]}


def simulate_argv(row: dict, config_path: str) -> list[str]:
    """`tt1d simulate` arguments repeating the run of ``row`` (floats written exactly)."""
    return ["simulate", "--config", str(config_path),
            f"--initial={row['x0']!r},{row['z0']!r},{row['phi0_deg']!r}",
            "--noise-deg", repr(row["noise_deg"]), "--outlier-ratio", repr(row["outlier_ratio"]),
            "--dropout-ratio", repr(row["dropout_ratio"]), "--landmarks", str(row["landmarks"]),
            "--seed", str(row["seed"])]


def simulate_command(row: dict, config_path: str) -> str:
    """The shell command of `simulate_argv`."""
    return "tt1d " + " ".join(shlex.quote(a) for a in simulate_argv(row, config_path))
