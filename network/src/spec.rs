//! What PencilNet is, once: its blocks, its shape for a grid, and its input.
//!
//! Six `conv 3x3 -> batch norm -> ReLU` blocks with a 2x2 max-pool after the first five,
//! flatten in H, W, C order, dense to rows x cols x 5 (docs/MODEL.md, "The network").
//! Every form of the network (the candle model, the inference fast path, the CPU trainer)
//! is built from [`BLOCKS`] and [`PencilNetConfig`], and takes its input from
//! [`normalise_input`].

use gatelight_vision::grid::GridSpec;

/// Filters per block, from the authors' network.
pub const FILTERS: [usize; 6] = [16, 32, 16, 16, 16, 16];
/// Input channels of the first convolution as stored (the Keras model takes three equal
/// channels; the forward pass sums the kernel over them and runs on one).
pub const STORED_INPUT_CHANNELS: usize = 3;
/// Keras's batch-norm momentum 0.997 is candle's 1 - 0.997.
pub const BN_MOMENTUM: f64 = 0.003;
pub const BN_EPS: f64 = 1e-5;

/// One `conv 3x3 -> batch norm -> ReLU [-> 2x2 max-pool]` block.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BlockSpec {
    /// Tensor-name prefix: `block1` .. `block6`.
    pub name: &'static str,
    /// Input channels of the convolution as stored in the weights.
    pub stored_input_channels: usize,
    /// Output channels (filters).
    pub filters: usize,
    /// Whether a 2x2 max-pool (stride 2, flooring) follows.
    pub pool: bool,
    /// The first block: its stored 3-channel kernel is summed to run on the one-channel
    /// pencil image (the Keras model takes three equal channels).
    pub single_channel_input: bool,
}

/// The network's blocks in order.
pub const BLOCKS: [BlockSpec; 6] = [
    BlockSpec {
        name: "block1",
        stored_input_channels: STORED_INPUT_CHANNELS,
        filters: FILTERS[0],
        pool: true,
        single_channel_input: true,
    },
    inner("block2", 1, true),
    inner("block3", 2, true),
    inner("block4", 3, true),
    inner("block5", 4, true),
    inner("block6", 5, false),
];

/// Block `i` (0-based, not the first): it takes the previous block's filters.
const fn inner(name: &'static str, i: usize, pool: bool) -> BlockSpec {
    BlockSpec {
        name,
        stored_input_channels: FILTERS[i - 1],
        filters: FILTERS[i],
        pool,
        single_channel_input: false,
    }
}

/// One pencil-image pixel as the network's input: gray level scaled to [0, 1].
#[inline]
pub fn input_value(pixel: u8) -> f32 {
    pixel as f32 / 255.0
}

/// A pencil image as the network's input, into `out` (same length).
pub fn normalise_input(pixels: &[u8], out: &mut [f32]) {
    for (d, &s) in out.iter_mut().zip(pixels) {
        *d = input_value(s);
    }
}

/// Shape of the network for a given grid (input size and output cells), and how its
/// batch norm tracks statistics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PencilNetConfig {
    pub grid: GridSpec,
    /// Weight of a new batch in the running statistics (candle's convention; Keras's
    /// momentum is 1 minus this). The authors' 0.997 needs thousands of steps to settle.
    pub bn_momentum: f64,
}

impl Default for PencilNetConfig {
    fn default() -> Self {
        Self {
            grid: GridSpec::default(),
            bn_momentum: BN_MOMENTUM,
        }
    }
}

impl PencilNetConfig {
    /// Spatial size after the five pools (floor at each).
    pub fn feature_size(&self) -> (usize, usize) {
        let (mut h, mut w) = (self.grid.height, self.grid.width);
        for _ in BLOCKS.iter().filter(|b| b.pool) {
            h /= 2;
            w /= 2;
        }
        (h, w)
    }

    pub fn flat_features(&self) -> usize {
        let (h, w) = self.feature_size();
        h * w * BLOCKS[BLOCKS.len() - 1].filters
    }

    /// Every tensor of the model: name and shape, in a stable order.
    pub fn tensor_shapes(&self) -> Vec<(String, Vec<usize>)> {
        let mut out = Vec::new();
        for b in &BLOCKS {
            let (name, f) = (b.name, b.filters);
            out.push((
                format!("{name}.conv.weight"),
                vec![f, b.stored_input_channels, 3, 3],
            ));
            out.push((format!("{name}.conv.bias"), vec![f]));
            for p in ["weight", "bias", "running_mean", "running_var"] {
                out.push((format!("{name}.bn.{p}"), vec![f]));
            }
        }
        out.push((
            "dense.weight".into(),
            vec![self.grid.len(), self.flat_features()],
        ));
        out.push(("dense.bias".into(), vec![self.grid.len()]));
        out
    }

    pub fn parameter_count(&self) -> usize {
        self.tensor_shapes()
            .iter()
            .map(|(_, s)| s.iter().product::<usize>())
            .sum()
    }
}
