//! How much noise a NoisyNet run's network kept (issue 15's noisy-layer lever): for each
//! model given (a BDQ checkpoint `model.bpk`, or a run directory holding one), the mean of
//! its noise scales `|sigma|` over each group of head layers, beside their initial value
//! `sigma_0 / sqrt(inputs)`, as one CSV row. A mean that fell far below its start means the
//! network learned to turn its exploration down; one that stayed near it, that it kept
//! exploring.
//!
//! ```text
//! cargo run --release -p robocluster-trainer --example noise_scales -- 0.5 runs/X3-set1-s1 ...
//! ```
//!
//! The first argument is the run's `sigma_0`. Columns: model, then for the value stream's
//! and the branches' hidden and output layers the mean `|sigma_W|` and its ratio to the
//! initial value.
use std::path::Path;

use anyhow::{Context, Result};
use robocluster_trainer::rl::net::LayerWeights;

mod common;

fn mean_abs(layers: &[&LayerWeights]) -> f64 {
    let (sum, n) = layers.iter().fold((0.0f64, 0usize), |(s, n), l| {
        let s = s + l.weight.iter().map(|w| f64::from(w.abs())).sum::<f64>();
        (s, n + l.weight.len())
    });
    sum / n.max(1) as f64
}

fn main() -> Result<()> {
    let mut args = std::env::args().skip(1);
    let sigma_0: f64 = args
        .next()
        .context("usage: noise_scales SIGMA_0 MODEL...")?
        .parse()
        .context("SIGMA_0 must be a number")?;
    println!(
        "model,value_hidden,value_hidden_ratio,value_out,value_out_ratio,\
         branch_hidden,branch_hidden_ratio,branch_out,branch_out_ratio"
    );
    for arg in args {
        let (file, net) = common::load_noisy(&arg)?;
        let scales = net
            .noise_scales()
            .with_context(|| format!("{}: no noise scales", file.display()))?;
        // Head layers: value hidden 0, value out 1, then each branch's hidden (even) and
        // out (odd): the four groups of the columns, in that order.
        let mut groups: [Vec<&LayerWeights>; 4] = Default::default();
        for (k, l) in scales.iter().enumerate() {
            groups[if k < 2 { k } else { 2 + k % 2 }].push(l);
        }
        let mut row = vec![display(&file)];
        for g in &groups {
            let mean = mean_abs(g);
            let start = g
                .first()
                .map_or(f64::NAN, |l| sigma_0 / (l.inputs as f64).sqrt());
            row.push(format!("{mean:.5}"));
            row.push(format!("{:.3}", mean / start));
        }
        println!("{}", row.join(","));
    }
    Ok(())
}

fn display(p: &Path) -> String {
    p.parent()
        .and_then(|d| d.file_name())
        .map_or_else(|| p.display().to_string(), |n| n.to_string_lossy().into())
}
