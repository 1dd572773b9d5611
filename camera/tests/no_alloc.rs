//! The per-frame hot paths allocate nothing once built.

#[global_allocator]
static A: awm_core::alloc_count::CountingAlloc = awm_core::alloc_count::CountingAlloc;

use awm_camera::{
    FrameMeta, Layout, Norm, PreprocessConfig, Preprocessor, Roi, frame_handoff, yuyv_to_rgb,
};
use awm_core::Timestamp;
use awm_core::alloc_count::count;

fn image(w: usize, h: usize) -> Vec<u8> {
    (0..w * h * 3).map(|i| (i * 31 % 251) as u8).collect()
}

#[test]
fn preprocessor_process_allocates_nothing() {
    let frames = [
        (640u32, 480u32, image(640, 480)),
        (1280, 720, image(1280, 720)),
    ];
    for layout in [Layout::Nchw, Layout::Nhwc] {
        for roi in [
            None,
            Some(Roi {
                x: 64,
                y: 32,
                w: 400,
                h: 400,
            }),
        ] {
            let cfg = PreprocessConfig {
                roi,
                out_w: 224,
                out_h: 224,
                layout,
                norm: Norm::ImageNet,
            };
            let mut p = Preprocessor::new(cfg).unwrap();
            let mut out = vec![0.0f32; p.output_len()];
            // Including the first frame (tables built in place) and a change of frame size.
            let ((), n) = count(|| {
                for (w, h, img) in &frames {
                    for _ in 0..3 {
                        p.process(img, *w, *h, &mut out).unwrap();
                    }
                }
            });
            assert_eq!(n, 0, "{layout:?} roi {roi:?}: {n} allocations");
        }
    }
    let mut p = Preprocessor::new(PreprocessConfig {
        norm: Norm::Raw,
        layout: Layout::Nhwc,
        ..PreprocessConfig::default()
    })
    .unwrap();
    let mut out = vec![0u8; p.output_len()];
    let img = &frames[0].2;
    let ((), n) = count(|| p.process_u8(img, 640, 480, &mut out).unwrap());
    assert_eq!(n, 0);
}

#[test]
fn handoff_and_yuyv_allocate_nothing() {
    let (w, h) = (640u32, 480u32);
    let yuyv: Vec<u8> = (0..w * h * 2).map(|i| (i % 256) as u8).collect();
    let mut rgb = vec![0u8; (w * h * 3) as usize];
    let (mut tx, mut rx) = frame_handoff(rgb.len());
    let (total, n) = count(|| {
        let mut total = 0u64;
        for seq in 0..10 {
            yuyv_to_rgb(&yuyv, w, h, &mut rgb).unwrap();
            let meta = FrameMeta {
                ts: Timestamp(seq),
                seq,
                width: w,
                height: h,
            };
            tx.publish(meta, &rgb).unwrap();
            tx.slot_mut()[0] = 1;
            tx.commit(meta, rgb.len()).unwrap();
            if let Some(f) = rx.latest() {
                total += f.data.len() as u64;
            }
        }
        total
    });
    assert_eq!(total, 10 * u64::from(w * h * 3));
    assert_eq!(n, 0);
}
