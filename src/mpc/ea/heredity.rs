//! Receding-horizon heredity: the best S' shifted by H genes as hot starts, the committed
//! genes pinned, and migrants adopted from other islands.

use super::{Ea, Problem, Start};

impl Ea {
    /// Prepares the population of a new computation interval: the best S' of the last
    /// interval shifted left by `shift` genes per block (tail L0, "control held"), the
    /// rest random; the first `pinned` genes of every block copied from the best heir
    /// (the committed values) so they are never searched.
    pub fn start_interval(
        &mut self,
        problem: &Problem,
        start: &Start,
        shift: usize,
        pinned: usize,
    ) {
        let (g, n, h) = (self.genes, self.s.population, self.horizon);
        self.pinned = pinned.min(h);
        let mut heirs = if self.initialised {
            self.s.heirs.min(n)
        } else {
            0
        };
        if std::mem::take(&mut self.has_immigrant) && self.initialised {
            // After this island's own heirs, so that its best stays first and an
            // island model of one is the plain EA, bit for bit.
            let slot = heirs.min(n - 1);
            self.pop[slot * g..(slot + 1) * g].copy_from_slice(&self.immigrant);
            heirs = slot + 1;
        }
        for c in 0..heirs {
            let row = &mut self.pop[c * g..(c + 1) * g];
            for b in 0..self.blocks {
                let blk = &mut row[b * h..(b + 1) * h];
                let k = shift.min(h);
                blk.copy_within(k.., 0);
                for v in &mut blk[h - k..] {
                    *v = self.zero[b];
                }
            }
        }
        for c in heirs..n {
            for b in 0..self.blocks {
                for j in 0..h {
                    let v = if j < self.pinned {
                        if heirs > 0 {
                            self.pop[b * h + j]
                        } else {
                            self.zero[b]
                        }
                    } else {
                        self.random_gene(b)
                    };
                    self.pop[c * g + b * h + j] = v;
                }
            }
        }
        if heirs == 0 {
            // The first interval commits "hold": its pinned genes decode to Δu = 0.
            for c in 0..n {
                for b in 0..self.blocks {
                    for j in 0..self.pinned {
                        self.pop[c * g + b * h + j] = self.zero[b];
                    }
                }
            }
        }
        for c in 0..n {
            problem.repair(
                &mut self.pop[c * g..(c + 1) * g],
                &start.u_prev,
                self.pinned,
            );
            self.cost[c] = f64::INFINITY;
        }
        self.initialised = true;
    }

    /// Receives another island's best chromosome (the island model's migration): at the
    /// next [`Ea::start_interval`] it is shifted like this island's heirs and kept as
    /// one more of them, replacing the worst heir when every place is one.
    pub fn immigrate(&mut self, genes: &[i32]) {
        self.immigrant.copy_from_slice(genes);
        self.has_immigrant = true;
    }

    /// Encodes the committed increments into the pinned genes of every chromosome, then
    /// re-applies the thresholds: every heir was shifted from its own sequence, so its
    /// free genes must be repaired against the commitment, not against its old first genes.
    pub fn pin(&mut self, problem: &Problem, start: &Start, committed_du: &[f64]) {
        let (g, h, p) = (self.genes, self.horizon, self.pinned);
        if p == 0 {
            return;
        }
        for (b, blk) in problem.blocks().iter().enumerate() {
            for j in 0..p {
                let du = committed_du[b * p + j];
                let gene = ((du - blk.du_min) / blk.resolution()).round();
                let gene = gene.clamp(0.0, f64::from(blk.levels)) as i32;
                for c in 0..self.s.population {
                    self.pop[c * g + b * h + j] = gene;
                }
            }
        }
        for c in 0..self.s.population {
            problem.repair(&mut self.pop[c * g..(c + 1) * g], &start.u_prev, p);
        }
    }

    /// Makes the increments `du` (a refined solution found elsewhere, with its cost
    /// and Ē*) the best chromosome, quantised to the genes' grid and repaired, so that
    /// heredity carries it into the next interval. The pinned genes stay as they are.
    pub(crate) fn adopt(
        &mut self,
        problem: &Problem,
        start: &Start,
        du: &[f64],
        cost: f64,
        err: f64,
    ) {
        let h = self.horizon;
        for (b, blk) in problem.blocks().iter().enumerate() {
            for j in self.pinned.min(h)..h {
                let x = ((du[b * h + j] - blk.du_min) / blk.resolution()).round();
                self.pop[b * h + j] = x.clamp(0.0, f64::from(blk.levels)) as i32;
            }
        }
        problem.repair(&mut self.pop[..self.genes], &start.u_prev, self.pinned);
        self.cost[0] = cost;
        self.err[0] = err;
    }
}
