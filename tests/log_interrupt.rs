//! An interrupt (Ctrl-C / SIGTERM, as the signal handler reports it) during a rewrite or a
//! LogWriter leaves no file behind. Its own test binary: the interrupt flag is per process.

mod log_support;

use dce::log::{interrupt, rewrite, Derived, LogWriter, ReadOptions};
use dce::msg::{ImageFamily, SchemaKind};
use log_support::*;

#[test]
fn interrupted_writers_leave_no_file() {
    let dir = tempfile::tempdir().unwrap();
    let input = write_log(
        &dir.path().join("in.mcap"),
        &Spec {
            frames: 100,
            ..Spec::default()
        },
    );
    let before = files_in(dir.path());

    // The interrupt arrives while frames are being transformed.
    let t = |f: &dce::log::DepthFrame| -> dce::Result<Vec<Derived>> {
        if f.index == 40 {
            interrupt::request();
        }
        Ok(vec![Derived::Image {
            suffix: "collision".into(),
            metres: f.image.depth_m.clone(),
        }])
    };
    let out = dir.path().join("out.mcap");
    let e = rewrite::rewrite(
        &input,
        &out,
        &ReadOptions::default(),
        &[],
        &t,
        &indicatif::ProgressBar::hidden(),
    )
    .unwrap_err();
    assert!(matches!(e, dce::Error::Interrupted), "{e}");
    assert_eq!(files_in(dir.path()), before);

    // A LogWriter stops at the next write and its temporary file goes with it.
    let mut w = LogWriter::create(&dir.path().join("new.mcap"), "ros2").unwrap();
    let ch = w
        .add_channel(
            "/x",
            ImageFamily::Ros2Cdr,
            SchemaKind::Image,
            &Default::default(),
        )
        .unwrap();
    assert!(matches!(
        w.write(ch, 1, 1, b"abc"),
        Err(dce::Error::Interrupted)
    ));
    drop(w);
    assert_eq!(files_in(dir.path()), before);
}
