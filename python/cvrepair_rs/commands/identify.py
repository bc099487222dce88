"""`cvrepair identify ARCHIVE --calibration calibration.json --cad part.stl --out DIR`."""

from __future__ import annotations

from pathlib import Path

import typer

from cvrepair_rs.commands._common import (aliased, check_inputs, check_output, console, given_on_command_line,
                                          load_params, make_params, require_calibration, staged_output, user_errors)


def register(app: typer.Typer) -> None:
    """Add the ``identify`` command to the CLI app."""

    @app.command("identify", cls=aliased({"--min-area": "--min-area-mm2"}))
    def identify_cmd(
        archive: Path = typer.Argument(..., help="scan archive (.h5) of the part to inspect"),
        out: Path = typer.Option(..., "--out", metavar="DIR", help="output folder (defects.json, PLYs, PNG maps, height field)"),
        calibration: Path | None = typer.Option(None, "--calibration", help="calibration.json (scanner and stage poses); required unless --allow-nominal"),
        cad: Path | None = typer.Option(None, "--cad", help="CAD mesh in the part frame (.stl/.obj/.ply); default: the archive's part/cad"),
        mounting: Path | None = typer.Option(None, "--mounting", help="prior T_stage_part0: 4x4 text file or JSON"),
        allow_nominal: bool = typer.Option(False, "--allow-nominal", help="accept the archive's nominal poses: without --calibration, or for a mount the calibration lacks"),
        k_sigma: float = typer.Option(5.0, "--k-sigma", help="defect threshold in noise standard deviations of the map"),
        min_area_mm2: float = typer.Option(2.0, "--min-area-mm2", help="smallest reported defect footprint, mm^2"),
        params_file: Path | None = typer.Option(None, "--params", help="TOML of stage parameters as `cvrepair config --dump` prints; reads [identify] (with [identify.icp]); flags override it"),
    ) -> None:
        """Register the scanned part to its CAD model, map the signed deviation and write the
        defects (part frame, mm) with figures and each defect's point cloud."""
        with user_errors():
            from cvrepair_rs.archive import read_scan
            from cvrepair_rs.errors import InputError
            from cvrepair_rs.identify import IdentifyParams, identify
            from cvrepair_rs.results import read_calibration

            require_calibration(calibration, allow_nominal)
            check_inputs({"ARCHIVE": archive, "--calibration": calibration, "--cad": cad, "--mounting": mounting})
            check_output(out, kind="dir")
            sections = load_params(params_file, ("identify",))
            options = {"--k-sigma": ("k_sigma", k_sigma)}
            # left at its default, the minimum area stays the model's data-derived one (at least
            # MIN_AREA_CELLS grid cells), as in the API
            if given_on_command_line("--min-area-mm2"):
                options["--min-area-mm2"] = ("min_area_mm2", min_area_mm2)
            params = make_params(IdentifyParams, options, sections.get("identify"))
            scan = read_scan(archive, load_intensity=False)  # checked here, before the heavy work
            calib = read_calibration(calibration) if calibration is not None else None
            if cad is None:
                if not scan.cad:
                    raise InputError(f"{archive}: the archive names no CAD file (part/cad is empty); pass --cad")
                cad = archive.parent / scan.cad
            # given the path, identify reads the archive itself and drops its profiles once they
            # are reconstructed (a Scan held here would stay resident through the whole stage)
            del scan
            insp = identify(archive, calib, cad, params=params, mounting=mounting, allow_nominal=allow_nominal)
            for msg in insp.warnings:
                console.print(f"[yellow]warning[/]: {msg}", highlight=False)
            with staged_output(out) as stage:
                insp.write(stage.path)
            reg = insp.registration
            console.print(f"registration: rmse {reg['rmse']:.4f} mm, fitness {reg['fitness']:.3f}, "
                          f"{'converged' if reg['converged'] else 'NOT converged'}; held: "
                          f"{', '.join(h['kind'] for h in reg['held_directions']) or 'none'}", highlight=False)
            for d in insp.defects:
                c = ", ".join(f"{v:.2f}" for v in d["centroid_mm"])
                console.print(f"defect {d['id']}: {d['kind']}, volume {d['volume_mm3']:.2f} mm^3, max height "
                              f"{d['max_height_mm']:.3f} mm, area {d['area_mm2']:.1f} mm^2 at ({c}) mm", highlight=False)
            console.print(f"{len(insp.defects)} defect(s); wrote {out}/defects.json", highlight=False)
