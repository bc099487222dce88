//! The plan stage (O.4): defect points -> height field -> layered path -> checks -> feed ->
//! robot frame -> G-code and TCP CSV.
//!
//! # Frames and units
//! The path is generated in the part frame P (docs/conventions.md): at stage angle `theta` a part
//! point is at `p_T = T_table_stage Rx(theta) T_stage_part0 p_P` in the table frame and at
//! `p_R = T_robot_table p_T` in the robot frame ([`CellFrames::robot_part`]). Lengths mm, angles
//! rad, speeds mm/s inside, feeds mm/min in the exports, times s. `phi` is the part's azimuth
//! (about +x_P from +y_P); `theta` is only ever the stage angle.
//!
//! # Steps
//! 1. [`height::height_field_from_points`]: the defect's points binned on a `(phi, x)`
//!    [`CylGrid`](crate::grid::CylGrid) over the nominal radius (radial rays onto the CAD),
//!    cell means smoothed and hole-filled by normalised convolution (box of `smoothing_mm`), a
//!    second pass without the points more than `spike_reject_mm` off the first, heights below
//!    `defect_threshold_mm` zeroed and the mask grown by one smoothing width.
//! 2. [`layers`]: a full-turn field is rolled so its seam lies in the widest band without excess
//!    (the generator treats rows as a linear range of angles); nothing above the coverage
//!    tolerance is [`PlanError::NothingToCut`]; the generator's passes are counted before any is
//!    generated (roughing layers `ceil((h_max - allowance) / a_p)`, per layer the rows above its
//!    level `stepover` apart at the tip, the finishing layer at its cusp-limited spacing found by
//!    bisection on the exact flat/ball envelope) and more than `max_passes` is refused.
//! 3. [`crate::toolpath::generate`]: layers, lines, leads and links with the exact-envelope gouge
//!    and coverage sweeps; [`crate::collision::check_path`] against the CAD, the stock of each
//!    layer, the chuck (stage frame) and the table (table frame).
//! 4. [`robot`]: every pass mapped into R and its feed scheduled ([`crate::feed::schedule`],
//!    time-optimal under per-axis velocity / acceleration and the chip-load feed); links timed as
//!    rapid trapezoids with the stage indexing in parallel.
//! 5. [`export`]: `toolpath.json` (the same keys as the Python CLI wrote), RS-274 G-code for
//!    LinuxCNC and the TCP CSV.

pub mod export;
pub mod height;
pub mod layers;
pub mod robot;

use nalgebra::{Matrix4, Vector3};
use serde::{Deserialize, Serialize};

use crate::collision::{self, CheckOptions, Obstacle, ObstacleFrame, ToolAssembly};
use crate::error::{Category, Error, Refusal, Result};
use crate::grid::{Cutter, CutterKind, HeightField};
use crate::mesh::Mesh;
use crate::toolpath::{self, PathParams};

pub use height::height_field_from_points;
pub use robot::{RobotLink, RobotPass};

/// Tool-path, tool, cell and kinematic parameters (mm, rad, s; feeds per the names). Field names
/// and defaults are those of the `[plan]` section (`cvrepair config --dump`, pydantic
/// `cvrepair_rs.plan.PlanParams`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlanParams {
    /// End mill shape.
    pub cutter_kind: CutterKind,
    /// Cutter radius (mm).
    pub cutter_radius_mm: f64,
    /// Cutting length from the tip (mm).
    pub flute_length_mm: f64,
    /// Number of teeth.
    pub flutes: u32,
    /// Spindle speed (rev/min).
    pub spindle_rpm: f64,
    /// Chip load (mm per tooth); the feed limit is `fz x flutes x rpm`.
    pub fz_mm: f64,
    /// Largest radial depth per roughing layer, a_p (mm).
    pub layer_depth_mm: f64,
    /// Roughing stepover, arc length at the tip (mm).
    pub stepover_mm: f64,
    /// Stock left by roughing for the final pass (mm).
    pub finishing_allowance_mm: f64,
    /// Material allowed above nominal after the path (mm).
    pub coverage_tol_mm: f64,
    /// Allowed penetration of the cutter into the nominal CAD (mm).
    pub gouge_tol_mm: f64,
    /// Quarter-arc lead-in/out radius (mm).
    pub lead_radius_mm: f64,
    /// Link clearance above the highest stock (mm).
    pub clearance_mm: f64,
    /// Height-field cell size along x and along the arc (mm).
    pub grid_mm: f64,
    /// Grid margin beyond the defect bbox + cutter + lead (mm).
    pub margin_mm: f64,
    /// Filtered height above nominal that counts as defect (mm).
    pub defect_threshold_mm: f64,
    /// Half-width of the box filter on binned points (mm).
    pub smoothing_mm: f64,
    /// Points this far off the smoothed field are ignored (mm).
    pub spike_reject_mm: f64,
    /// Tool holder radius (mm).
    pub holder_radius_mm: f64,
    /// Tool holder length (mm).
    pub holder_length_mm: f64,
    /// Spindle housing radius (mm).
    pub spindle_radius_mm: f64,
    /// Spindle housing length (mm).
    pub spindle_length_mm: f64,
    /// Chuck body radius (stage frame, along -x_S from 0; mm).
    pub chuck_radius_mm: f64,
    /// Chuck body length (mm).
    pub chuck_length_mm: f64,
    /// Closest approach of the cutter to the chuck face (mm).
    pub chuck_clearance_mm: f64,
    /// Table top height in the table frame (mm).
    pub table_z_mm: f64,
    /// Where lines are cut, about +x_S from +y_S (rad; pi/2 = top).
    pub work_azimuth_rad: f64,
    /// Robot Cartesian velocity limits (mm/s).
    pub v_max_mm_s: [f64; 3],
    /// Robot Cartesian acceleration limits (mm/s^2).
    pub a_max_mm_s2: [f64; 3],
    /// Link traverse speed (mm/s).
    pub rapid_mm_s: f64,
    /// Stage indexing speed (rad/s).
    pub stage_speed_rad_s: f64,
    /// Arc-length spacing of the feed-scheduling grid (mm).
    pub feed_grid_mm: f64,
    /// Link sampling step of the collision check, its error bound (mm).
    pub sampling_step_mm: f64,
    /// A path of more passes is refused before it is generated.
    pub max_passes: usize,
}

impl Default for PlanParams {
    fn default() -> Self {
        PlanParams {
            cutter_kind: CutterKind::Flat,
            cutter_radius_mm: 6.35,
            flute_length_mm: 20.0,
            flutes: 2,
            spindle_rpm: 8000.0,
            fz_mm: 0.05,
            layer_depth_mm: 5.0,
            stepover_mm: 6.35,
            finishing_allowance_mm: 0.5,
            coverage_tol_mm: 0.05,
            gouge_tol_mm: 0.01,
            lead_radius_mm: 3.0,
            clearance_mm: 5.0,
            grid_mm: 0.5,
            margin_mm: 4.0,
            defect_threshold_mm: 0.15,
            smoothing_mm: 1.0,
            spike_reject_mm: 1.0,
            holder_radius_mm: 12.0,
            holder_length_mm: 30.0,
            spindle_radius_mm: 40.0,
            spindle_length_mm: 100.0,
            chuck_radius_mm: 45.0,
            chuck_length_mm: 40.0,
            chuck_clearance_mm: 2.0,
            table_z_mm: -120.0,
            work_azimuth_rad: std::f64::consts::FRAC_PI_2,
            v_max_mm_s: [250.0; 3],
            a_max_mm_s2: [1500.0; 3],
            rapid_mm_s: 150.0,
            stage_speed_rad_s: 1.0,
            feed_grid_mm: 0.5,
            sampling_step_mm: 0.5,
            max_passes: 500,
        }
    }
}

impl PlanParams {
    /// Chip-load feed limit `f_z x flutes x n`, mm/s.
    pub fn feed_max_mm_s(&self) -> f64 {
        self.fz_mm * self.flutes as f64 * self.spindle_rpm / 60.0
    }
    /// The cutter these parameters describe.
    pub fn cutter(&self) -> Cutter {
        Cutter { kind: self.cutter_kind, radius: self.cutter_radius_mm, length: self.flute_length_mm }
    }
}

/// Why the plan stage refuses (fields: the values at fault and the limits, mm unless named).
#[derive(Debug, Clone, PartialEq, thiserror::Error, Serialize)]
#[serde(tag = "reason", rename_all = "snake_case")]
pub enum PlanError {
    /// The height field holds no excess above the coverage tolerance: nothing to mill.
    #[error("no excess material above the coverage tolerance {tolerance_mm} mm (largest height {max_excess_mm:.4} mm): nothing to cut")]
    NothingToCut {
        /// Largest excess of the field.
        max_excess_mm: f64,
        /// `coverage_tol_mm`.
        tolerance_mm: f64,
    },
    /// The generator would make more passes than `max_passes` (counted before generating).
    #[error("the path would need more than {max_passes} passes (max_passes): {n_roughing_layers} roughing layers of at most layer_depth_mm = {layer_depth_mm} mm for {max_excess_mm:.3} mm of excess (finishing allowance {finishing_allowance_mm} mm), lines {stepover_mm} mm apart (stepover_mm); counted {passes_counted} passes in the first {layers_counted} layers. Check the layer depth and stepover (mm), or raise max_passes")]
    TooManyPasses {
        /// The cap.
        max_passes: usize,
        /// Roughing layers the field needs.
        n_roughing_layers: usize,
        /// `layer_depth_mm`.
        layer_depth_mm: f64,
        /// Largest excess of the field.
        max_excess_mm: f64,
        /// `finishing_allowance_mm`.
        finishing_allowance_mm: f64,
        /// `stepover_mm`.
        stepover_mm: f64,
        /// Passes counted when the cap was passed.
        passes_counted: usize,
        /// Layers counted so far.
        layers_counted: usize,
    },
    /// The path would cut into the nominal surface.
    #[error("the path would gouge the nominal surface by {max_gouge_mm:.4} mm (> gouge_tol_mm = {tolerance_mm})")]
    Gouge {
        /// Deepest penetration below nominal.
        max_gouge_mm: f64,
        /// `gouge_tol_mm`.
        tolerance_mm: f64,
    },
    /// Reachable cells keep material above the coverage tolerance.
    #[error("the path leaves {uncovered_cells} reachable cells above the coverage tolerance (max {max_remaining_mm:.3} mm > {tolerance_mm} mm)")]
    Uncovered {
        /// Cells above the tolerance.
        uncovered_cells: usize,
        /// Largest material left.
        max_remaining_mm: f64,
        /// `coverage_tol_mm`.
        tolerance_mm: f64,
    },
    /// A move collides (the first in program order).
    #[error("the path is refused: {message}")]
    Collision {
        /// The collision described (move, bodies, depth, point).
        message: String,
        /// Index of the move in program order.
        move_index: usize,
        /// Tool body.
        body: String,
        /// Obstacle name.
        obstacle: String,
        /// Penetration depth.
        depth_mm: f64,
        /// A contact point, part frame.
        point_mm: [f64; 3],
    },
    /// The CAD's size does not match the defect points (a CAD in metres is 1000x too small).
    #[error("{cad_name}: units? the CAD's outer radius about x_P is {cad_radius_mm:.6} (x = {cad_x_min_mm:.6}..{cad_x_max_mm:.6}) but the defect points lie at radius {points_radius_mm:.6} mm, {ratio:.4}x larger; the CAD must be in mm in the part frame (a CAD in metres is 1000x too small)")]
    CadUnits {
        /// Name of the CAD in messages.
        cad_name: String,
        /// Largest vertex distance from the x axis.
        cad_radius_mm: f64,
        /// CAD x extent.
        cad_x_min_mm: f64,
        /// CAD x extent.
        cad_x_max_mm: f64,
        /// Median radius of the defect points.
        points_radius_mm: f64,
        /// `points_radius / cad_radius`, expected within 0.2..5.
        ratio: f64,
    },
    /// The defect points lie outside the CAD's x range: not the same part frame.
    #[error("{cad_name}: the defect points lie at x = {points_x_min_mm:.3}..{points_x_max_mm:.3} mm, outside the CAD's x = {cad_x_min_mm:.3}..{cad_x_max_mm:.3} mm; are the defects and the CAD in the same part frame?")]
    FrameMismatch {
        /// Name of the CAD in messages.
        cad_name: String,
        /// Points' x extent.
        points_x_min_mm: f64,
        /// Points' x extent.
        points_x_max_mm: f64,
        /// CAD x extent.
        cad_x_min_mm: f64,
        /// CAD x extent.
        cad_x_max_mm: f64,
    },
    /// No defect point lies within the defects' bounding box (grown by 1 mm).
    #[error("defect points: none lies within the defects' bbox {bbox_min_mm:?} .. {bbox_max_mm:?} mm")]
    NoPointsInBbox {
        /// Bbox corner, part frame.
        bbox_min_mm: [f64; 3],
        /// Bbox corner, part frame.
        bbox_max_mm: [f64; 3],
    },
}

impl PlanError {
    fn category(&self) -> Category {
        match self {
            PlanError::CadUnits { .. } | PlanError::FrameMismatch { .. } | PlanError::NoPointsInBbox { .. } => Category::Input,
            _ => Category::Planning,
        }
    }
}

impl From<PlanError> for Error {
    fn from(e: PlanError) -> Self {
        Error::Refused(Refusal::from_stage(e.category(), &e))
    }
}

/// The transforms a plan needs (4x4, mm): `T_robot_table` (hand-eye), `T_table_stage`
/// (calibration), `T_stage_part0` (the part's mounting at theta = 0).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CellFrames {
    /// Table -> robot.
    pub t_robot_table: Matrix4<f64>,
    /// Stage -> table.
    pub t_table_stage: Matrix4<f64>,
    /// Part -> stage at theta = 0.
    pub t_stage_part0: Matrix4<f64>,
}

impl CellFrames {
    /// Check the three transforms (rigid to 1e-6).
    pub fn validate(&self) -> Result<()> {
        crate::frames::validate_rigid(&self.t_robot_table, "T_robot_table")?;
        crate::frames::validate_rigid(&self.t_table_stage, "T_table_stage")?;
        crate::frames::validate_rigid(&self.t_stage_part0, "T_stage_part0")
    }
    /// Part -> robot at stage angle `theta` (rad).
    pub fn robot_part(&self, theta: f64) -> Matrix4<f64> {
        self.t_robot_table * self.t_table_stage * rx(theta) * self.t_stage_part0
    }
}

/// Homogeneous rotation by `a` rad about +x (as `cvrepair_rs.frames.Rx`).
pub(crate) fn rx(a: f64) -> Matrix4<f64> {
    let (c, s) = (a.cos(), a.sin());
    let mut m = Matrix4::identity();
    m[(1, 1)] = c;
    m[(1, 2)] = -s;
    m[(2, 1)] = s;
    m[(2, 2)] = c;
    m
}

fn rz(a: f64) -> Matrix4<f64> {
    let (c, s) = (a.cos(), a.sin());
    let mut m = Matrix4::identity();
    m[(0, 0)] = c;
    m[(0, 1)] = -s;
    m[(1, 0)] = s;
    m[(1, 1)] = c;
    m
}

/// The cell's fixed obstacles: the chuck (a cylinder in the stage frame along -x_S from the chuck
/// face at x_S = 0) and the table top (a slab in the table frame at `table_z_mm`).
pub fn cell_obstacles(p: &PlanParams) -> Result<Vec<Obstacle>> {
    let mut chuck = rz(-std::f64::consts::FRAC_PI_2); // the cylinder's local +y along +x_S
    chuck[(0, 3)] = -p.chuck_length_mm / 2.0;
    let mut table = Matrix4::identity();
    table[(2, 3)] = p.table_z_mm - 10.0;
    table[(0, 3)] = 200.0;
    Ok(vec![
        Obstacle::cylinder("chuck", p.chuck_length_mm / 2.0, p.chuck_radius_mm, ObstacleFrame::Stage,
                           collision::isometry_from(&chuck, "chuck pose")?)?,
        Obstacle::cuboid("table", [600.0, 600.0, 10.0], ObstacleFrame::Table, collision::isometry_from(&table, "table pose")?)?,
    ])
}

/// The computed checks of a plan (JSON as `toolpath.json: checks`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Checks {
    /// Gouge check.
    pub gouge: GougeCheck,
    /// Coverage check.
    pub coverage: CoverageCheck,
    /// Collision check.
    pub collision: CollisionCheck,
}

/// The gouge check: deepest penetration of the cutter below nominal over every sample.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GougeCheck {
    /// Whether it passed.
    pub passed: bool,
    /// Deepest penetration (mm, >= 0).
    pub max_gouge_mm: f64,
    /// `gouge_tol_mm`.
    pub tolerance_mm: f64,
    /// How it was computed.
    pub method: String,
}

/// The coverage check: material left above nominal over the reachable cells.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CoverageCheck {
    /// Whether it passed.
    pub passed: bool,
    /// Largest material left (mm).
    pub max_remaining_mm: f64,
    /// Reachable cells above the tolerance.
    pub uncovered_cells: usize,
    /// `coverage_tol_mm`.
    pub tolerance_mm: f64,
}

/// The collision check (`passed: null, skipped: true` when it was not run).
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(untagged)]
pub enum CollisionCheck {
    /// The check ran (a plan is only returned when it passed).
    Ran {
        /// Always true in a returned plan.
        passed: bool,
        /// Moves checked.
        moves: usize,
        /// Shape queries run.
        queries: usize,
        /// Obstacle names.
        obstacles: Vec<String>,
        /// Link sampling step (mm).
        sampling_step_mm: f64,
        /// How it was computed.
        method: String,
    },
    /// The check was skipped.
    Skipped {
        /// `None`.
        passed: Option<bool>,
        /// `true`.
        skipped: bool,
    },
}

/// A planned, checked and scheduled repair path.
#[derive(Debug, Clone)]
pub struct PlannedPath {
    /// The height field planned (after the seam roll).
    pub height_field: HeightField,
    /// The generator's part-frame path and its sweeps.
    pub path: toolpath::ToolPath,
    /// Passes in the robot frame with their feed schedule.
    pub passes: Vec<RobotPass>,
    /// Links in the robot frame with their times.
    pub links: Vec<RobotLink>,
    /// The checks.
    pub checks: Checks,
    /// Passes + links (s).
    pub cycle_time_s: f64,
    /// The parameters used.
    pub params: PlanParams,
    /// The cell's transforms.
    pub frames: CellFrames,
}

/// Plan, check and schedule a repair path for the excess in `hf` (part frame).
///
/// `cad`: the nominal part in P; `cad_x_range_mm`: its axial extent (mm; `None` takes the mesh's
/// vertices); `obstacles`: extra bodies beside the chuck and the table; `check_collisions`:
/// false skips the collision check. Errors: [`PlanError`] refusals (nothing to cut, too many
/// passes, gouge, coverage, collision), [`Error::Planning`] for an unreachable defect or
/// infeasible feed limits, [`Error::Input`] for invalid fields or parameters.
pub fn plan_height_field(
    hf: &HeightField,
    cad: &Mesh,
    cad_x_range_mm: Option<[f64; 2]>,
    frames: &CellFrames,
    p: &PlanParams,
    obstacles: &[Obstacle],
    check_collisions: bool,
) -> Result<PlannedPath> {
    let hf = layers::seam_outside_excess(hf);
    // A malformed field is the generator's to name; only a valid one is checked here.
    if hf.validate().is_ok() {
        let h_max = hf.max_excess();
        if !(h_max > p.coverage_tol_mm) {
            return Err(PlanError::NothingToCut { max_excess_mm: h_max, tolerance_mm: p.coverage_tol_mm }.into());
        }
        layers::check_pass_count(&hf, h_max, p)?;
    }
    frames.validate()?;
    let cad_x = cad_x_range_mm.unwrap_or_else(|| mesh_x_range(cad));
    // The tool tip may not bring the cutter within chuck_clearance of the chuck face (x_S = 0,
    // about x_P = 0 for a chucked part) and may overhang the free end by the cutter radius.
    let x_tip = [p.chuck_clearance_mm + p.cutter_radius_mm + p.lead_radius_mm, cad_x[1] + p.cutter_radius_mm];
    let base_t = frames.t_robot_table.try_inverse().map(|m| Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]));
    let base_s = match (base_t, frames.t_table_stage.try_inverse()) {
        (Some(b), Some(ts)) => {
            let v = ts * nalgebra::Vector4::new(b.x, b.y, b.z, 1.0);
            Some([v.x, v.y, v.z])
        }
        _ => None,
    };
    let cutter = p.cutter();
    let path_params = PathParams {
        layer_depth: p.layer_depth_mm,
        stepover: p.stepover_mm,
        finishing_allowance: p.finishing_allowance_mm,
        coverage_tol: p.coverage_tol_mm,
        lead_radius: p.lead_radius_mm,
        clearance: p.clearance_mm,
        x_tip_range: x_tip,
        work_azimuth: p.work_azimuth_rad,
        t_stage_part0: frames.t_stage_part0,
        robot_base_stage: base_s,
    };
    let path = toolpath::generate(&hf, &cutter, &path_params)?;
    let max_gouge = path.max_gouge.max(0.0);
    let gouge = GougeCheck {
        passed: max_gouge <= p.gouge_tol_mm,
        max_gouge_mm: max_gouge,
        tolerance_mm: p.gouge_tol_mm,
        method: "exact flat/ball envelope swept over the height-field grid at half-cell steps".into(),
    };
    let coverage = CoverageCheck {
        passed: path.uncovered_cells == 0,
        max_remaining_mm: path.max_remaining,
        uncovered_cells: path.uncovered_cells,
        tolerance_mm: p.coverage_tol_mm,
    };
    if !gouge.passed {
        return Err(PlanError::Gouge { max_gouge_mm: max_gouge, tolerance_mm: p.gouge_tol_mm }.into());
    }
    if !coverage.passed {
        return Err(PlanError::Uncovered {
            uncovered_cells: path.uncovered_cells,
            max_remaining_mm: path.max_remaining,
            tolerance_mm: p.coverage_tol_mm,
        }
        .into());
    }
    let collision = if check_collisions {
        let mut obs = cell_obstacles(p)?;
        obs.extend(obstacles.iter().cloned());
        let assembly = ToolAssembly {
            cutter,
            holder_radius: p.holder_radius_mm,
            holder_length: p.holder_length_mm,
            spindle_radius: p.spindle_radius_mm,
            spindle_length: p.spindle_length_mm,
        };
        let opts = CheckOptions { gouge_tol: p.gouge_tol_mm, sampling_step: p.sampling_step_mm, ..CheckOptions::default() };
        let rep = collision::check_path(&path, &hf, &assembly, Some(&cad.trimesh), &obs, &frames.t_table_stage,
                                        &frames.t_stage_part0, &opts)?;
        if let Some(c) = rep.first {
            return Err(PlanError::Collision {
                message: c.describe(),
                move_index: c.move_index,
                body: c.body,
                obstacle: c.obstacle,
                depth_mm: c.depth,
                point_mm: c.point,
            }
            .into());
        }
        CollisionCheck::Ran {
            passed: true,
            moves: rep.moves,
            queries: rep.queries,
            obstacles: obs.iter().map(|o| o.name.clone()).collect(),
            sampling_step_mm: p.sampling_step_mm,
            method: "parry3d linear shape casting on passes, sampled distance on links".into(),
        }
    } else {
        CollisionCheck::Skipped { passed: None, skipped: true }
    };
    let (passes, pass_time) = robot::schedule(&path, frames, p)?;
    let (links, link_time) = robot::links(&path, frames, p);
    Ok(PlannedPath {
        height_field: hf,
        path,
        passes,
        links,
        checks: Checks { gouge, coverage, collision },
        cycle_time_s: pass_time + link_time,
        params: p.clone(),
        frames: *frames,
    })
}

/// Axial extent of a mesh's vertices (mm).
pub fn mesh_x_range(mesh: &Mesh) -> [f64; 2] {
    mesh.trimesh
        .vertices()
        .iter()
        .fold([f64::INFINITY, f64::NEG_INFINITY], |a, v| [a[0].min(v.x), a[1].max(v.x)])
}

/// Refuse a CAD whose size does not match the defect points (mm, part frame): a CAD in metres
/// is 1000x smaller than the scan and its radial rays would all miss; and points outside the
/// CAD's x range (5 % margin) are in another frame.
pub fn check_cad_scale(cad: &Mesh, points: &[[f64; 3]], cad_name: &str) -> Result<()> {
    let verts = cad.trimesh.vertices();
    let r_cad = verts.iter().map(|v| v.y.hypot(v.z)).fold(f64::NEG_INFINITY, f64::max);
    let [x0, x1] = mesh_x_range(cad);
    let r_pts = crate::numeric::median_in_place(&mut points.iter().map(|q| q[1].hypot(q[2])).collect::<Vec<_>>());
    let ratio = if r_cad > 0.0 { r_pts / r_cad } else { f64::INFINITY };
    if !(0.2 < ratio && ratio < 5.0) {
        return Err(PlanError::CadUnits {
            cad_name: cad_name.into(),
            cad_radius_mm: r_cad,
            cad_x_min_mm: x0,
            cad_x_max_mm: x1,
            points_radius_mm: r_pts,
            ratio,
        }
        .into());
    }
    let margin = 0.05 * (x1 - x0);
    let (px0, px1) = points.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |a, q| (a.0.min(q[0]), a.1.max(q[0])));
    if px1 < x0 - margin || px0 > x1 + margin {
        return Err(PlanError::FrameMismatch {
            cad_name: cad_name.into(),
            points_x_min_mm: px0,
            points_x_max_mm: px1,
            cad_x_min_mm: x0,
            cad_x_max_mm: x1,
        }
        .into());
    }
    Ok(())
}

/// Plan the repair of the excess defects whose part-frame points are `points` (mm) and whose
/// merged bounding box is `bbox_min_mm .. bbox_max_mm`: points within the bbox grown by 1 mm are
/// kept, the CAD's scale and frame are checked, the height field is built
/// ([`height_field_from_points`]) and planned ([`plan_height_field`]). `cad_name` names the CAD
/// in errors.
#[allow(clippy::too_many_arguments)]
pub fn plan_points(
    points: &[[f64; 3]],
    bbox_min_mm: [f64; 3],
    bbox_max_mm: [f64; 3],
    cad: &Mesh,
    cad_name: &str,
    cad_x_range_mm: Option<[f64; 2]>,
    frames: &CellFrames,
    p: &PlanParams,
    obstacles: &[Obstacle],
) -> Result<PlannedPath> {
    let (lo, hi) = (bbox_min_mm, bbox_max_mm);
    let inside: Vec<[f64; 3]> = points
        .iter()
        .filter(|q| (0..3).all(|k| q[k] >= lo[k] - 1.0 && q[k] <= hi[k] + 1.0))
        .copied()
        .collect();
    if inside.is_empty() {
        return Err(PlanError::NoPointsInBbox { bbox_min_mm: lo, bbox_max_mm: hi }.into());
    }
    check_cad_scale(cad, &inside, cad_name)?;
    let hf = height_field_from_points(&inside, cad, lo, hi, p)?;
    plan_height_field(&hf, cad, cad_x_range_mm, frames, p, obstacles, true)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn params_round_trip_and_defaults_match_the_pydantic_model() {
        let p = PlanParams::default();
        let json = serde_json::to_value(&p).unwrap();
        assert_eq!(json["cutter_kind"], "flat");
        assert_eq!(json["v_max_mm_s"], serde_json::json!([250.0, 250.0, 250.0]));
        let back: PlanParams = serde_json::from_value(json).unwrap();
        assert_eq!(back, p);
        let partial: PlanParams = serde_json::from_str(r#"{"layer_depth_mm": 2.0}"#).unwrap();
        assert_eq!(partial.layer_depth_mm, 2.0);
        assert_eq!(partial.stepover_mm, 6.35);
        assert!(serde_json::from_str::<PlanParams>(r#"{"layer_depht_mm": 2.0}"#).is_err());
        assert!((p.feed_max_mm_s() - 0.05 * 2.0 * 8000.0 / 60.0).abs() < 1e-12);
    }

    #[test]
    fn nothing_to_cut_is_a_refusal_with_fields() {
        let e: Error = PlanError::NothingToCut { max_excess_mm: 0.01, tolerance_mm: 0.05 }.into();
        match e {
            Error::Refused(r) => {
                assert_eq!(r.category, Category::Planning);
                assert_eq!(r.reason, "nothing_to_cut");
                assert_eq!(r.fields["max_excess_mm"], serde_json::json!(0.01));
                assert!(r.message.ends_with("nothing to cut"), "{}", r.message);
            }
            other => panic!("{other:?}"),
        }
    }
}
