"""`cvrepair calibrate ARCHIVE... --radius-mm 25 --out DIR`: calibration.json and Fig. 9-like figures."""

from __future__ import annotations

import threading
from pathlib import Path

import typer

from cvrepair_rs.commands._common import (aliased, check_inputs, check_number, check_output, console, load_params, make_params,
                                          staged_output, user_errors)


def _figures_warm_up() -> threading.Thread:
    """Start :func:`cvrepair_rs.calibration_figures.warm_up` (matplotlib's imports, fonts and
    text caches) on a thread, to run while the native stage computes with the GIL released. A
    failure there is left to the figures themselves, which import and draw the same again."""

    def run() -> None:
        try:
            from cvrepair_rs.calibration_figures import warm_up

            warm_up()
        except Exception:  # noqa: BLE001 - write_figures repeats it and reports the error
            pass

    thread = threading.Thread(target=run, name="calibration-figures-warm-up", daemon=True)
    thread.start()
    return thread


def register(app: typer.Typer) -> None:
    """Add this module's command(s) to the CLI app."""

    @app.command("calibrate", cls=aliased({"--radius": "--radius-mm"}))
    def calibrate_cmd(
        archives: list[Path] = typer.Argument(..., help="scan archives of the standard cylinder: one cross-section scan and the other mounts' scans"),
        radius_mm: float = typer.Option(25.0, "--radius-mm", help="nominal radius of the standard cylinder, mm"),
        out: Path = typer.Option(Path("."), "--out", metavar="DIR", help="output folder for calibration.json and the figures"),
        fix_radius: bool = typer.Option(False, "--fix-radius", help="hold the radius at --radius-mm instead of estimating it"),
        require_alpha_rc: bool = typer.Option(False, "--require-alpha-rc", help="fail if alpha_rc is not observable (one station)"),
        figures: bool = typer.Option(True, "--figures/--no-figures", help="write the PNG figures"),
        tilt_prior_deg: float = typer.Option(0.5, "--tilt-prior-deg", help="tolerance (std) of the cross-section laser's tilt about nominal, deg; 0 = no prior"),
        params_file: Path | None = typer.Option(None, "--params", help="TOML of stage parameters as `cvrepair config --dump` prints; reads [calibration]; flags override it"),
    ) -> None:
        """Calibrate the stage misalignment (alpha_rc, d_rc, eccentricity) and every scanner mount
        from scans of the standard cylinder; writes OUT/calibration.json (CONVENTIONS)."""
        with user_errors():
            from cvrepair_rs.archive import read_scan
            from cvrepair_rs.calibrate import CalibrationParams, calibrate, write_calibration

            check_inputs({"ARCHIVE": archives})
            check_output(out, kind="dir")
            check_number("--radius-mm", radius_mm, gt=0, unit="mm")
            sections = load_params(params_file, ("calibration",))
            params = make_params(CalibrationParams, {"--tilt-prior-deg": ("tilt_prior_deg", tilt_prior_deg),
                                                     "--fix-radius": ("fit_radius", not fix_radius),
                                                     "--require-alpha-rc": ("require_alpha_rc", require_alpha_rc)},
                                 sections.get("calibration"))
            scans = [read_scan(p, load_intensity=False) for p in archives]
            warm = _figures_warm_up() if figures else None
            cal = calibrate(scans, radius_mm=radius_mm, params=params)
            with staged_output(out) as stage:
                path = write_calibration(stage.path / "calibration.json", cal)
                figure_paths = []
                if figures:
                    warm.join()
                    from cvrepair_rs.calibration_figures import write_figures

                    figure_paths = write_figures(scans, cal, stage.path)
            console.print(f"wrote {stage.final(path)}", highlight=False)
            if cal["alpha_rc_observable"]:
                console.print(f"alpha_rc = {cal['alpha_rc_deg']:.4f} +- {cal['alpha_rc_deg_std']:.4f} deg, "
                              f"d_rc = {cal['d_rc_mm']:.4f} +- {cal['d_rc_mm_std']:.4f} mm", highlight=False)
            for note in cal["notes"]:
                console.print(f"note: {note}", highlight=False)
            ecc = ", ".join(f"{e:.4f}" for e in cal["eccentricity_mm"])
            console.print(f"eccentricity per station = [{ecc}] mm, radius = {cal['radius_mm']:.4f} +- {cal['radius_mm_std']:.4f} mm",
                          highlight=False)
            for name, c in cal["compensation"].items():
                console.print(f"{name}: systematic radial deviation {c['before']['systematic_rms_mm']:.3f} -> "
                              f"{c['after']['systematic_rms_mm']:.3f} mm ({100 * c['reduction']:.1f}% less)", highlight=False)
            for p in figure_paths:
                console.print(f"wrote {stage.final(p)}", highlight=False)
