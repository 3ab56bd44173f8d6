//! A gantry crane: a cart on a rail, pushed by a force, with a load hanging from it.
//! The state is [x, phi, x_dot, phi_dot]: the cart's position (m), the swing angle from
//! the vertical (rad, positive towards +x) and their rates.

pub mod tanks; // the second example of docs/custom-plant.md: a plant without rates

use evompc::config::{ConfigError, Params};
use evompc::model::Model;

const G: f64 = 9.81;

/// The crane's parameters, from `[plant.params]` (or `[model.params]`).
#[derive(Debug, Clone)]
pub struct Crane {
    /// Cart mass (kg).
    pub cart_mass: f64,
    /// Load mass (kg), a point at the end of the rope.
    pub load_mass: f64,
    /// Rope length (m).
    pub length: f64,
    /// Viscous friction of the cart on its rail (N·s/m).
    pub cart_friction: f64,
    /// Viscous damping of the swing at the pivot (N·m·s/rad).
    pub swing_damping: f64,
}

impl Crane {
    /// Reads and checks each parameter; a bad one is a `file:line:col` error at its key.
    pub fn from_params(p: &Params) -> Result<Crane, ConfigError> {
        let crane = Crane {
            cart_mass: p.positive("cart_mass", 1.0)?,
            load_mass: p.positive("load_mass", 0.5)?,
            length: p.in_range("length", 0.6, 0.05..=5.0)?,
            cart_friction: p.non_negative("cart_friction", 0.5)?,
            swing_damping: p.non_negative("swing_damping", 0.002)?,
        };
        if crane.load_mass > 20.0 * crane.cart_mass {
            return Err(p.error("load_mass", "more than 20 times the cart's: not a crane"));
        }
        Ok(crane)
    }
}

impl Model for Crane {
    fn name(&self) -> &str {
        "crane"
    }
    fn state_names(&self) -> &[&'static str] {
        &["x", "phi", "x_dot", "phi_dot"]
    }
    fn state_units(&self) -> &[&'static str] {
        &["m", "rad", "m/s", "rad/s"]
    }
    fn input_names(&self) -> &[&'static str] {
        &["force"]
    }
    fn input_units(&self) -> &[&'static str] {
        &["N"]
    }
    fn dof(&self) -> usize {
        2
    }
    fn derivative(&self, x: &[f64], u: &[f64], dx: &mut [f64]) {
        let (m_c, m, l) = (self.cart_mass, self.load_mass, self.length);
        let (v, w) = (x[2], x[3]);
        let (s, c) = x[1].sin_cos();
        // Lagrange's equations of cart and pendulum, solved for the two accelerations.
        let swing = self.swing_damping * w;
        let acc = (u[0] - self.cart_friction * v + m * s * (G * c + l * w * w) + c * swing / l)
            / (m_c + m * s * s);
        dx[0] = v;
        dx[1] = w;
        dx[2] = acc;
        dx[3] = -(c * acc + G * s) / l - swing / (m * l * l);
    }
    fn energy(&self, x: &[f64]) -> Option<f64> {
        let (m_c, m, l) = (self.cart_mass, self.load_mass, self.length);
        let (v, w) = (x[2], x[3]);
        let kinetic =
            0.5 * (m_c + m) * v * v + m * l * x[1].cos() * v * w + 0.5 * m * l * l * w * w;
        Some(kinetic - m * G * l * x[1].cos())
    }
    fn boxed_clone(&self) -> Box<dyn Model> {
        Box::new(self.clone())
    }
}
