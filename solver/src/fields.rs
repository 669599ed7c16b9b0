//! Cell-centred copies of the fields and their x–z averages, for output (VTK snapshots and
//! `profiles.csv`). Nothing here feeds back into the step.
//!
//! Every array is indexed `(j · nz + k) · nx + i`: the solver's fields without their plane
//! padding ([`Grid::idx`] of a grid with none); a writer that needs another order permutes.

use rayon::prelude::*;

use crate::conformation::{ConfLayout, XX, XY, XZ, YY, YZ, ZZ};
use crate::diagnostics::min_eigenvalue;
use crate::grid::{Grid, inc};
use crate::model::Model;
use crate::params::WALL_SPEED;
use crate::particles::Vec3;

/// The fields at the cell centres.
#[derive(Debug, Clone, PartialEq)]
pub struct CellFields {
    /// x-velocity: the mean of the cell's two x-faces.
    pub u: Vec<f64>,
    /// y-velocity: the mean of the cell's two y-faces.
    pub v: Vec<f64>,
    /// z-velocity: the mean of the cell's two z-faces.
    pub w: Vec<f64>,
    /// Pressure (stored at the centres).
    pub p: Vec<f64>,
    /// `B = I + C`, components xx, yy, zz, xy, xz, yz; `None` for a Newtonian fluid.
    pub b: Option<[Vec<f64>; 6]>,
    /// Smallest eigenvalue of `B` per cell; `None` for a Newtonian fluid.
    pub min_eig_b: Option<Vec<f64>>,
    /// 1 where the cell centre lies inside a particle (nearest periodic image in x and z), 0
    /// elsewhere; `None` without particles.
    pub particle: Option<Vec<u8>>,
}

/// x–z averages of the fields over each cell plane `j` (a profile across the gap).
#[derive(Debug, Clone, PartialEq)]
pub struct Profiles {
    /// y of the cell centres.
    pub y: Vec<f64>,
    /// Mean x-velocity.
    pub u: Vec<f64>,
    /// Mean `B` components xx, yy, zz, xy, xz, yz (the identity for a Newtonian fluid).
    pub b: [Vec<f64>; 6],
    /// Mean polymer shear stress `(1 − η_r) C_xy / De` (0 for a Newtonian fluid).
    pub tau_p_xy: Vec<f64>,
    /// Mean total shear stress: `η_r ∂u/∂y` (centred: the mean u on the y-faces above and
    /// below the plane, the wall speed at a wall) plus `tau_p_xy`.
    pub tau_xy: Vec<f64>,
}

/// The conformation's component order as the output names it (xx, yy, zz, xy, xz, yz).
const COMPONENTS: [usize; 6] = [XX, YY, ZZ, XY, XZ, YZ];

impl Model {
    /// The fields interpolated to the cell centres.
    pub fn cell_fields(&self) -> CellFields {
        let grid = *self.grid();
        let s = self.state();
        let Grid { nx, nz, .. } = grid;
        let plane = grid.plane();
        let per_plane = |f: &(dyn Fn(usize, usize, usize) -> f64 + Sync)| -> Vec<f64> {
            let mut out = vec![0.0; grid.cells()];
            out.par_chunks_mut(plane).enumerate().for_each(|(j, row)| {
                for k in 0..nz {
                    for i in 0..nx {
                        row[k * nx + i] = f(i, j, k);
                    }
                }
            });
            out
        };
        let u =
            per_plane(&|i, j, k| 0.5 * (s.u[grid.idx(i, j, k)] + s.u[grid.idx(inc(i, nx), j, k)]));
        let v = per_plane(&|i, j, k| 0.5 * (s.v[grid.idx(i, j, k)] + s.v[grid.idx(i, j + 1, k)]));
        let w =
            per_plane(&|i, j, k| 0.5 * (s.w[grid.idx(i, j, k)] + s.w[grid.idx(i, j, inc(k, nz))]));
        let p = grid.unpad(&s.p);
        let (b, min_eig_b) = match &s.conf {
            Some(c) => {
                let n = grid.cells();
                // C is stored plane by plane, the six components of a plane one after another
                // (`ConfLayout`).
                let layout = ConfLayout::of(&grid);
                let b: [Vec<f64>; 6] = std::array::from_fn(|m| {
                    let (q, unit) = (COMPONENTS[m], if m < 3 { 1.0 } else { 0.0 });
                    let mut out = vec![0.0; n];
                    out.par_chunks_mut(plane).enumerate().for_each(|(j, row)| {
                        let src = &c[layout.component_plane(q, j)];
                        for (o, x) in row.iter_mut().zip(src) {
                            *o = unit + x;
                        }
                    });
                    out
                });
                let lmin = (0..n)
                    .into_par_iter()
                    .map(|at| {
                        min_eigenvalue(b[0][at], b[1][at], b[2][at], b[3][at], b[4][at], b[5][at])
                    })
                    .collect();
                (Some(b), Some(lmin))
            }
            None => (None, None),
        };
        let particle = self.particle_shapes().map(|shapes| {
            let states = &s.particles;
            let (lx, lz) = (nx as f64 * grid.h, nz as f64 * grid.h);
            let mut out = vec![0u8; grid.cells()];
            out.par_chunks_mut(plane).enumerate().for_each(|(j, row)| {
                let y = grid.yc(j);
                for k in 0..nz {
                    let z = (k as f64 + 0.5) * grid.h;
                    for i in 0..nx {
                        let x = (i as f64 + 0.5) * grid.h;
                        let inside = shapes.iter().zip(states).any(|(shape, st)| {
                            let nearest = |d: f64, l: f64| d - l * (d / l).round();
                            let d: Vec3 = [
                                nearest(x - st.position[0], lx),
                                y - st.position[1],
                                nearest(z - st.position[2], lz),
                            ];
                            shape.contains_body(st.orientation.to_body(d))
                        });
                        row[k * nx + i] = u8::from(inside);
                    }
                }
            });
            out
        });
        CellFields {
            u,
            v,
            w,
            p,
            b,
            min_eig_b,
            particle,
        }
    }

    /// The x–z averaged profiles across the gap. Each plane's mean is summed in index order,
    /// so the numbers do not depend on the thread count.
    pub fn profiles(&self) -> Profiles {
        let grid = *self.grid();
        let s = self.state();
        let fluid = self.config().fluid;
        let (plane, ny, h) = (grid.plane(), grid.ny, grid.h);
        let mean = |data: &[f64], j: usize| -> f64 {
            data[grid.plane_range(j)].iter().sum::<f64>() / plane as f64
        };
        let y: Vec<f64> = (0..ny).map(|j| grid.yc(j)).collect();
        let u: Vec<f64> = (0..ny).map(|j| mean(&s.u, j)).collect();
        let b: [Vec<f64>; 6] = std::array::from_fn(|m| {
            (0..ny)
                .map(|j| {
                    let q = COMPONENTS[m];
                    let c = s.conf.as_ref().map_or(0.0, |c| {
                        let values = &c[ConfLayout::of(&grid).component_plane(q, j)];
                        values.iter().sum::<f64>() / plane as f64
                    });
                    if m < 3 { 1.0 + c } else { c }
                })
                .collect()
        });
        let k = fluid.polymer.map_or(0.0, |p| (1.0 - fluid.eta_r) / p.de);
        let tau_p_xy: Vec<f64> = b[3].iter().map(|bxy| k * bxy).collect();
        // ∂u/∂y at the centre of plane j: the difference of the mean u on the y-faces above
        // and below (the mean of the planes on either side; the wall speed ∓1/2 at the walls)
        // over h, i.e. centred inside.
        let wall = WALL_SPEED;
        let face = |j: usize| -> f64 {
            match j {
                0 => -wall,
                j if j == ny => wall,
                j => 0.5 * (u[j - 1] + u[j]),
            }
        };
        let tau_xy = (0..ny)
            .map(|j| fluid.eta_r * (face(j + 1) - face(j)) / h + tau_p_xy[j])
            .collect();
        Profiles {
            y,
            u,
            b,
            tau_p_xy,
            tau_xy,
        }
    }
}

#[cfg(test)]
mod tests {
    use crate::conformation::ConfLayout;
    use crate::model::Model;
    use crate::params::{Fluid, InitialFlow, ModelConfig, Polymer};
    use crate::{Grid, Scene};

    fn couette(polymer: Option<Polymer>, eta_r: f64) -> Model {
        couette_on(Grid::new(6, 8, 5, 1.0 / 8.0), polymer, eta_r)
    }

    fn couette_on(grid: Grid, polymer: Option<Polymer>, eta_r: f64) -> Model {
        Model::with_scene(
            ModelConfig {
                grid,
                fluid: Fluid {
                    re: 0.5,
                    eta_r,
                    polymer,
                },
                initial: InitialFlow::Couette,
                dt: 1e-3,
                conformation: Default::default(),
                formulation: Default::default(),
            },
            &Scene::default(),
        )
        .unwrap()
    }

    #[test]
    fn couette_flow_is_u_equals_y_at_the_centres_with_unit_total_shear_stress() {
        let m = couette(None, 1.0);
        let f = m.cell_fields();
        let g = *m.grid();
        for j in 0..g.ny {
            for k in 0..g.nz {
                for i in 0..g.nx {
                    let at = g.idx(i, j, k);
                    assert!((f.u[at] - g.yc(j)).abs() < 1e-15);
                    assert_eq!((f.v[at], f.w[at]), (0.0, 0.0));
                }
            }
        }
        assert!(f.b.is_none() && f.min_eig_b.is_none() && f.particle.is_none());
        let p = m.profiles();
        for j in 0..g.ny {
            assert!((p.y[j] - g.yc(j)).abs() < 1e-15 && (p.u[j] - g.yc(j)).abs() < 1e-15);
            assert!((p.tau_xy[j] - 1.0).abs() < 1e-13, "{}", p.tau_xy[j]);
            assert_eq!(p.tau_p_xy[j], 0.0);
            assert_eq!(
                [p.b[0][j], p.b[1][j], p.b[2][j], p.b[3][j]],
                [1.0, 1.0, 1.0, 0.0]
            );
        }
    }

    #[test]
    fn each_conformation_component_lands_in_its_own_array_and_plane() {
        let polymer = Polymer {
            de: 1.0,
            alpha: 0.2,
        };
        // the second grid's planes are padded in the conformation's layout
        for grid in [Grid::new(6, 8, 5, 1.0 / 8.0), Grid::new(32, 4, 16, 0.25)] {
            let mut m = couette_on(grid, Some(polymer), 0.091);
            let g = *m.grid();
            let plane = g.plane();
            // C_q of cell (i, j, k) = q + 10 j + 0.01 (k nx + i): every value says where it is
            let layout = ConfLayout::of(&g);
            assert_eq!(layout.stride() > plane, g.nx == 32);
            let c = m.state_mut().conf.as_mut().unwrap();
            for j in 0..g.ny {
                for q in 0..6 {
                    for (r, x) in c[layout.component_plane(q, j)].iter_mut().enumerate() {
                        *x = q as f64 + 10.0 * j as f64 + 0.01 * r as f64;
                    }
                }
            }
            let f = m.cell_fields();
            let b = f.b.as_ref().unwrap();
            let order = [
                super::XX,
                super::YY,
                super::ZZ,
                super::XY,
                super::XZ,
                super::YZ,
            ];
            for (m_, &q) in order.iter().enumerate() {
                let unit = if m_ < 3 { 1.0 } else { 0.0 };
                for j in 0..g.ny {
                    for r in 0..plane {
                        let want = unit + (q as f64 + 10.0 * j as f64 + 0.01 * r as f64);
                        assert_eq!(b[m_][j * plane + r], want);
                    }
                }
            }
            let p = m.profiles();
            let k = (1.0 - 0.091) / polymer.de;
            for j in 0..g.ny {
                let mean_r = 0.01 * (plane - 1) as f64 / 2.0;
                let want = super::XY as f64 + 10.0 * j as f64 + mean_r;
                assert!((p.b[3][j] - want).abs() < 1e-12);
                assert!((p.tau_p_xy[j] - k * want).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn the_particle_indicator_wraps_across_the_periodic_boundaries() {
        use crate::particles::{Motion, ParticleSpec, WallContact};
        let indicator = |x: f64, z: f64| {
            let scene = Scene {
                particles: vec![ParticleSpec {
                    a: 0.25,
                    b: 0.125,
                    position: [x, 0.05, z],
                    axis: [0.8, 0.0, 0.6],
                    motion: Motion::Fixed,
                    density_ratio: 1.0,
                }],
                spacing: 1.0,
                contact: WallContact::default(),
                kernel: Default::default(),
            };
            let cfg = ModelConfig {
                grid: Grid::new(16, 16, 16, 1.0 / 16.0),
                fluid: Fluid {
                    re: 0.5,
                    eta_r: 1.0,
                    polymer: None,
                },
                initial: InitialFlow::Couette,
                dt: 1e-3,
                conformation: Default::default(),
                formulation: Default::default(),
            };
            let m = Model::with_scene(cfg, &scene).unwrap();
            (*m.grid(), m.cell_fields().particle.unwrap())
        };
        // the centre at the box's corner in x and z: the same set of cells as at the middle,
        // shifted by half the box (8 cells) in both, i.e. cut by both periodic boundaries
        let (g, middle) = indicator(0.5, 0.5);
        let (_, corner) = indicator(0.0, 0.0);
        let inside = middle.iter().filter(|&&x| x == 1).count();
        let volume = 4.0 / 3.0 * std::f64::consts::PI * 0.25 * 0.125 * 0.125;
        assert!(
            (inside as f64 * g.h.powi(3) / volume - 1.0).abs() < 0.15,
            "{inside} cells"
        );
        for j in 0..g.ny {
            for k in 0..g.nz {
                for i in 0..g.nx {
                    let shifted = g.idx((i + 8) % g.nx, j, (k + 8) % g.nz);
                    assert_eq!(corner[shifted], middle[g.idx(i, j, k)], "cell {i} {j} {k}");
                }
            }
        }
        assert!(corner[g.idx(0, 8, 0)] == 1 && corner[g.idx(15, 8, 15)] == 1);
    }
}
