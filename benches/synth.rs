//! Synthetic sequence rendering speed. Issue targets on 2 cores: at least 20 frames/s at 640x192
//! and 5 frames/s at 1241x376. Measures `Sequence::render` (ray casting + photometric pipeline,
//! no file IO) on the built-in drive; `dashpose synth` prints the end-to-end rate with IO.
use criterion::{criterion_group, criterion_main, Criterion};
use dashpose::synth::{Preset, Sequence, SynthConfig};

fn render(c: &mut Criterion) {
    let mut group = c.benchmark_group("synth");
    group.sample_size(10);
    for (w, h) in [(640, 192), (1241, 376)] {
        let mut cfg = SynthConfig::new(Preset::Kitti, 0).with_size(w, h);
        cfg.frames = Some(20);
        let seq = Sequence::new(cfg).expect("valid config");
        let mut k = 0;
        group.bench_function(format!("render_{w}x{h}"), |b| {
            b.iter(|| {
                k = (k + 1) % seq.len();
                seq.render(k)
            })
        });
    }
    group.finish();
}

criterion_group!(benches, render);
criterion_main!(benches);
