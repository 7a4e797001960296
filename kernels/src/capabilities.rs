//! What an adapter's shader compiler offers beyond WebGPU's baseline, as faster kernels would use it: f16
//! arithmetic (`SHADER_F16`), subgroup operations and their width (`SUBGROUP`), and the shapes of wgpu's
//! experimental cooperative matrices (`EXPERIMENTAL_COOPERATIVE_MATRIX`, tensor-core style tile products).
//! `prep devices` prints it for every adapter, so a user can see what a machine's GPU would give the kernels
//! before running them. Reading it opens no device.

/// One cooperative-matrix configuration the adapter accepts: C (M × N) += A (M × K) · B (K × N).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CooperativeMatrixShape {
    pub m: u32,
    pub n: u32,
    pub k: u32,
    /// Element type of A and B, and of the accumulator C.
    pub inputs: wgpu::CooperativeScalarType,
    pub accumulator: wgpu::CooperativeScalarType,
}

#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ShaderCapabilities {
    pub f16: bool,
    /// The smallest and largest subgroup width, when the adapter has subgroup operations.
    pub subgroups: Option<(u32, u32)>,
    /// Empty when the adapter does not offer cooperative matrices.
    pub cooperative_matrix: Vec<CooperativeMatrixShape>,
}

impl ShaderCapabilities {
    pub fn of(adapter: &wgpu::Adapter) -> Self {
        let features = adapter.features();
        let info = adapter.get_info();
        let cooperative_matrix =
            if features.contains(wgpu::Features::EXPERIMENTAL_COOPERATIVE_MATRIX) {
                adapter
                    .cooperative_matrix_properties()
                    .into_iter()
                    .map(|p| CooperativeMatrixShape {
                        m: p.m_size,
                        n: p.n_size,
                        k: p.k_size,
                        inputs: p.ab_type,
                        accumulator: p.cr_type,
                    })
                    .collect()
            } else {
                Vec::new()
            };
        ShaderCapabilities {
            f16: features.contains(wgpu::Features::SHADER_F16),
            subgroups: features
                .contains(wgpu::Features::SUBGROUP)
                .then_some((info.subgroup_min_size, info.subgroup_max_size)),
            cooperative_matrix,
        }
    }
}

impl std::fmt::Display for CooperativeMatrixShape {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{}×{}×{} {:?}→{:?}",
            self.m, self.n, self.k, self.inputs, self.accumulator
        )
    }
}

impl std::fmt::Display for ShaderCapabilities {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let yes_no = |b: bool| if b { "yes" } else { "no" };
        write!(f, "shader f16: {}, subgroups: ", yes_no(self.f16))?;
        match self.subgroups {
            Some((min, max)) if min == max => write!(f, "{min} lanes")?,
            Some((min, max)) => write!(f, "{min}–{max} lanes")?,
            None => write!(f, "no")?,
        }
        write!(f, ", cooperative matrix: ")?;
        if self.cooperative_matrix.is_empty() {
            return write!(f, "no");
        }
        let shapes: Vec<String> = self
            .cooperative_matrix
            .iter()
            .map(|s| s.to_string())
            .collect();
        write!(f, "{}", shapes.join(", "))
    }
}
