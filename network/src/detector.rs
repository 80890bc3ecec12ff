//! The detector the infer stage runs, on the device it was given: the CPU fast path
//! ([`InferenceNet`]) on the CPU, candle's [`PencilNet`] in eval mode anywhere else
//! (the Jetson's GPU with the `cuda` feature). Both check the weights the same way
//! (names, shapes, finite values) before anything runs.

use candle_core::{DType, Device, Tensor};

use crate::inference::InferenceNet;
use crate::reference::ReferenceNet;
use crate::spec::PencilNetConfig;
use crate::weights::WeightsError;

pub enum Detector {
    Cpu(InferenceNet),
    Candle(CandleDetector),
}

pub struct CandleDetector {
    net: ReferenceNet,
    device: Device,
    config: PencilNetConfig,
}

fn read_error(e: candle_core::Error) -> WeightsError {
    WeightsError::Read {
        name: "(file)".into(),
        message: e.to_string(),
    }
}

impl Detector {
    /// The fast path on the CPU, candle's model on any other device.
    pub fn load(
        bytes: &[u8],
        config: &PencilNetConfig,
        device: &Device,
    ) -> Result<Self, WeightsError> {
        if device.is_cpu() {
            return Ok(Self::Cpu(InferenceNet::from_safetensors(bytes, config)?));
        }
        Self::load_candle(bytes, config, device)
    }

    /// candle's model on `device`, the CPU included (what the GPU path runs, checkable
    /// on a machine without one).
    pub fn load_candle(
        bytes: &[u8],
        config: &PencilNetConfig,
        device: &Device,
    ) -> Result<Self, WeightsError> {
        // The fast path's loader is the one check of names, shapes and values.
        InferenceNet::from_safetensors(bytes, config)?;
        let net = ReferenceNet::from_safetensors(bytes, *config, device).map_err(read_error)?;
        Ok(Self::Candle(CandleDetector {
            net,
            device: device.clone(),
            config: *config,
        }))
    }

    /// Threads per forward pass on the CPU fast path (the same outputs for any number);
    /// candle's model keeps its own threading.
    pub fn set_threads(&mut self, threads: usize) {
        if let Self::Cpu(net) = self {
            net.set_threads(threads);
        }
    }

    /// The fast path's threads per forward pass; `None` for candle's model.
    pub fn threads(&self) -> Option<usize> {
        match self {
            Self::Cpu(net) => Some(net.threads()),
            Self::Candle(_) => None,
        }
    }

    /// Where it runs, for the logs.
    pub fn device_name(&self) -> String {
        match self {
            Self::Cpu(_) => "cpu (fast path)".into(),
            Self::Candle(c) => format!("{:?} (candle)", c.device.location()),
        }
    }

    /// One image (`height * width` values in [0, 1]) to the output grid
    /// (`rows * cols * 5`).
    pub fn forward(&mut self, image: &[f32], out: &mut [f32]) -> Result<(), WeightsError> {
        match self {
            Self::Cpu(net) => net.forward(image, out),
            Self::Candle(c) => c.forward(image, out),
        }
    }
}

impl CandleDetector {
    fn forward(&self, image: &[f32], out: &mut [f32]) -> Result<(), WeightsError> {
        let g = self.config.grid;
        if image.len() != g.height * g.width {
            return Err(WeightsError::Input {
                got: image.len(),
                expected: g.height * g.width,
            });
        }
        let run = || -> candle_core::Result<Vec<f32>> {
            let x = Tensor::from_slice(image, (1, 1, g.height, g.width), &self.device)?;
            self.net
                .forward_t(&x, false)?
                .flatten_all()?
                .to_dtype(DType::F32)?
                .to_vec1()
        };
        let y = run().map_err(|e| WeightsError::Read {
            name: "(forward)".into(),
            message: e.to_string(),
        })?;
        if y.len() != out.len() {
            return Err(WeightsError::Input {
                got: out.len(),
                expected: y.len(),
            });
        }
        out.copy_from_slice(&y);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::weights::{named_tensors, to_safetensors, trained_like};

    fn weights(config: &PencilNetConfig) -> Vec<u8> {
        let vm = trained_like(config, 7);
        to_safetensors(&named_tensors(&vm, config).unwrap()).unwrap()
    }

    #[test]
    fn the_candle_path_computes_what_the_fast_path_does() {
        let config = PencilNetConfig::default();
        let bytes = weights(&config);
        let mut fast = Detector::load(&bytes, &config, &Device::Cpu).unwrap();
        let mut candle = Detector::load_candle(&bytes, &config, &Device::Cpu).unwrap();
        assert!(matches!(fast, Detector::Cpu(_)));
        assert!(matches!(candle, Detector::Candle(_)));
        let g = config.grid;
        let image: Vec<f32> = (0..g.height * g.width)
            .map(|i| ((i * 7919) % 251) as f32 / 250.0)
            .collect();
        let (mut a, mut b) = (vec![0f32; g.len()], vec![0f32; g.len()]);
        fast.forward(&image, &mut a).unwrap();
        candle.forward(&image, &mut b).unwrap();
        let scale = a.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-3);
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() <= 1e-4 * scale, "{x} vs {y}");
        }
        assert!(candle.forward(&image[1..], &mut b).is_err());
    }

    #[test]
    fn the_candle_path_rejects_what_the_fast_path_rejects() {
        let config = PencilNetConfig::default();
        let vm = trained_like(&config, 7);
        let mut tensors = named_tensors(&vm, &config).unwrap();
        let i = tensors
            .iter()
            .position(|(n, _)| n == "block2.conv.weight")
            .unwrap();
        // Its input and output channels swapped: the same values in the wrong shape.
        tensors[i].1 = tensors[i].1.transpose(0, 1).unwrap().contiguous().unwrap();
        let transposed = to_safetensors(&tensors).unwrap();
        let e = Detector::load_candle(&transposed, &config, &Device::Cpu)
            .err()
            .unwrap();
        assert!(e.to_string().contains("block2.conv.weight"), "{e}");
        let mut tensors = named_tensors(&vm, &config).unwrap();
        tensors[0].1 = (tensors[0].1.clone() * f64::NAN).unwrap();
        let name = tensors[0].0.clone();
        let nan = to_safetensors(&tensors).unwrap();
        let e = Detector::load_candle(&nan, &config, &Device::Cpu)
            .err()
            .unwrap();
        assert!(
            matches!(&e, WeightsError::NotFinite { name: n } if *n == name),
            "{e}"
        );
        assert!(Detector::load_candle(b"not safetensors", &config, &Device::Cpu).is_err());
    }
}
