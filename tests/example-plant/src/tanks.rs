//! Two tanks in cascade: a pump fills the upper tank, which drains through an orifice
//! into the lower one, which drains out. The state is [h1, h2]: the two levels (m), both
//! measured by level gauges, neither with a rate. The input is the pump's flow q (m³/s),
//! which cannot run backwards.

use evompc::config::{ConfigError, Params};
use evompc::model::Model;

const G: f64 = 9.81;

/// The tanks' parameters, from `[plant.params]` (or `[model.params]`).
#[derive(Debug, Clone)]
pub struct Tanks {
    /// Cross-section of each tank (m²).
    pub area: [f64; 2],
    /// Cross-section of each tank's outlet orifice (m²): no default, a rig measures them.
    pub outlet: [f64; 2],
    /// Below this level (m) the outflow is taken linear in h: √h has an unbounded slope
    /// at 0, which no fixed-step integrator survives.
    pub linear_below: f64,
}

impl Tanks {
    /// Reads and checks each parameter; a bad one is a `file:line:col` error at its key.
    pub fn from_params(p: &Params) -> Result<Tanks, ConfigError> {
        let tanks = Tanks {
            area: [p.positive("area1", 0.002)?, p.positive("area2", 0.002)?],
            outlet: [p.required("a1")?, p.required("a2")?],
            linear_below: p.in_range("linear_below", 0.001, 1e-6..=0.05)?,
        };
        for (name, (a, area)) in ["a1", "a2"].iter().zip(tanks.outlet.iter().zip(tanks.area)) {
            if !(*a > 0.0 && *a < area) {
                return Err(p.error(
                    name,
                    format!("must be > 0 and below the tank's area {area} m²"),
                ));
            }
        }
        Ok(tanks)
    }

    /// Outflow of an orifice of area `a` under level `h` (m³/s): Torricelli's a √(2 g h),
    /// linear below `linear_below`, none from an empty tank.
    fn outflow(&self, a: f64, h: f64) -> f64 {
        let h0 = self.linear_below;
        let h = h.max(0.0);
        let root = if h < h0 { h / h0.sqrt() } else { h.sqrt() };
        a * (2.0 * G).sqrt() * root
    }
}

impl Model for Tanks {
    fn name(&self) -> &str {
        "tanks"
    }
    fn state_names(&self) -> &[&'static str] {
        &["h1", "h2"]
    }
    fn state_units(&self) -> &[&'static str] {
        &["m", "m"]
    }
    fn input_names(&self) -> &[&'static str] {
        &["q"]
    }
    fn input_units(&self) -> &[&'static str] {
        &["m^3/s"]
    }
    fn is_measured(&self, _state: usize) -> bool {
        true // a level gauge on each tank
    }
    fn derivative(&self, x: &[f64], u: &[f64], dx: &mut [f64]) {
        let q12 = self.outflow(self.outlet[0], x[0]);
        let q2 = self.outflow(self.outlet[1], x[1]);
        dx[0] = (u[0] - q12) / self.area[0];
        dx[1] = (q12 - q2) / self.area[1];
    }
    fn boxed_clone(&self) -> Box<dyn Model> {
        Box::new(self.clone())
    }
}
