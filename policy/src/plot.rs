//! The loss curve of a training run, as SVG.

use crate::checkpoint::LossPoint;
use anyhow::Result;
use plotters::prelude::*;
use std::path::Path;

pub fn loss_curve(path: &Path, history: &[LossPoint]) -> Result<()> {
    if history.is_empty() {
        return Ok(());
    }
    host::report::font_once()?;
    let root = SVGBackend::new(path, (800, 480)).into_drawing_area();
    root.fill(&WHITE)?;
    let max_step = history.last().map(|p| p.step).unwrap_or(1).max(1);
    let ys = history
        .iter()
        .flat_map(|p| std::iter::once(p.train_loss).chain(p.val_loss))
        .filter(|v| v.is_finite() && *v > 0.0);
    let (lo, hi) = ys.fold((f64::MAX, f64::MIN), |(a, b), v| (a.min(v), b.max(v)));
    let (lo, hi) = if lo <= hi {
        (lo * 0.9, hi * 1.1)
    } else {
        (1e-3, 1.0)
    };
    let mut chart = ChartBuilder::on(&root)
        .caption("ACT training loss (L1 + KL·w)", ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(60)
        .build_cartesian_2d(0u64..max_step, (lo..hi).log_scale())?;
    chart
        .configure_mesh()
        .x_desc("step")
        .y_desc("loss")
        .draw()?;
    chart
        .draw_series(LineSeries::new(
            history.iter().map(|p| (p.step, p.train_loss)),
            &BLUE,
        ))?
        .label("train")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE));
    chart
        .draw_series(LineSeries::new(
            history
                .iter()
                .filter_map(|p| p.val_loss.map(|v| (p.step, v))),
            &RED,
        ))?
        .label("validation")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RED));
    chart.configure_series_labels().border_style(BLACK).draw()?;
    root.present()?;
    Ok(())
}
