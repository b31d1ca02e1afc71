//! End-to-end tests of what a build must never do, whatever it is given: delete or replace
//! files it did not write, write among its input images, decode past its limit, read outside
//! its images folder, hang on a pipe, or accept a setting that makes its output unusable.

mod common;

use std::path::Path;

use common::*;

fn ok_person(f: &Fixture, name: &str) {
    let mut m = canvas(640, 480, GREY);
    person(&mut m, 200, 100, 300, 400);
    f.image(name, &m);
}

/// A fixture with two good rows.
fn two_rows() -> Fixture {
    let f = Fixture::new();
    ok_person(&f, "a.png");
    ok_person(&f, "b.png");
    f.csv(
        "image,caption",
        &[vec![b"a.png", b"a person"], vec![b"b.png", b"another"]],
    );
    f
}

fn stderr(out: &std::process::Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn build_into(f: &Fixture, out: &Path, extra: &[&str]) -> std::process::Output {
    f.command(out, extra).output_bounded().expect("run tpp")
}

#[test]
fn a_non_empty_folder_that_is_not_a_build_is_refused_and_left_as_it_was() {
    let f = two_rows();
    let out = f.out();
    std::fs::create_dir_all(out.join("shards")).expect("mkdir");
    std::fs::write(out.join("shards/mine.parquet"), b"my data").expect("write");
    std::fs::write(out.join("shards/shard-00000.parquet"), b"also mine").expect("write");
    std::fs::write(out.join("rejected.parquet"), b"my rejects").expect("write");
    for extra in [&[][..], &["--overwrite"][..]] {
        let r = build_into(&f, &out, extra);
        assert_eq!(r.status.code(), Some(1), "{}", stderr(&r));
        assert!(
            stderr(&r).contains("not empty and is not a tpp build"),
            "{}",
            stderr(&r)
        );
    }
    // Told to write beside them, it still refuses to take a name that is in use.
    let r = build_into(&f, &out, &["--allow-non-empty"]);
    assert_eq!(r.status.code(), Some(1), "{}", stderr(&r));
    assert!(stderr(&r).contains("is not tpp's"), "{}", stderr(&r));
    assert_eq!(
        std::fs::read(out.join("shards/mine.parquet")).expect("kept"),
        b"my data"
    );
    assert_eq!(
        std::fs::read(out.join("shards/shard-00000.parquet")).expect("kept"),
        b"also mine"
    );
    assert_eq!(
        std::fs::read(out.join("rejected.parquet")).expect("kept"),
        b"my rejects"
    );
    assert!(!out.join(".tpp").exists(), "nothing of tpp's was created");
}

#[test]
fn beside_other_files_a_build_and_its_overwrite_touch_only_their_own() {
    let f = two_rows();
    let out = f.out();
    std::fs::create_dir_all(&out).expect("mkdir");
    std::fs::write(out.join("notes.txt"), b"keep me").expect("write");
    let r = build_into(&f, &out, &["--allow-non-empty", "--shard-rows", "1"]);
    assert_eq!(r.status.code(), Some(0), "{}", stderr(&r));
    assert_eq!(read_shards(&out).len(), 2);
    // The user then keeps a file of their own in shards/: neither an overwrite nor a resumed
    // build of other settings may remove it.
    std::fs::write(out.join("shards/notes.parquet"), b"mine").expect("write");
    let r = build_into(&f, &out, &["--overwrite", "--shard-rows", "2"]);
    assert_eq!(r.status.code(), Some(0), "{}", stderr(&r));
    assert_eq!(
        std::fs::read(out.join("notes.txt")).expect("kept"),
        b"keep me"
    );
    assert_eq!(
        std::fs::read(out.join("shards/notes.parquet")).expect("kept"),
        b"mine"
    );
    assert!(
        !out.join("shards/shard-00001.parquet").exists(),
        "the old build's second shard was removed"
    );
    assert_eq!(read_shards(&out).len(), 2);
}

#[test]
fn an_output_folder_overlapping_the_images_is_refused_before_anything_is_written() {
    let f = two_rows();
    let inside = f.images.join("out");
    let above = f.dir.path().to_path_buf();
    for out in [f.images.clone(), inside.clone(), above] {
        let r = build_into(&f, &out, &["--allow-non-empty", "--overwrite"]);
        assert_eq!(
            r.status.code(),
            Some(1),
            "{}: {}",
            out.display(),
            stderr(&r)
        );
        assert!(stderr(&r).contains("overlap"), "{}", stderr(&r));
    }
    // Through a symlink too.
    let link = f.path("link-to-images");
    std::os::unix::fs::symlink(&f.images, &link).expect("symlink");
    let r = build_into(&f, &link.join("new"), &[]);
    assert_eq!(r.status.code(), Some(1), "{}", stderr(&r));
    assert!(f.images.join("a.png").is_file() && f.images.join("b.png").is_file());
    assert!(!inside.exists() && !f.images.join(".tpp").exists());
}

#[test]
fn an_output_path_that_is_a_file_is_a_user_error() {
    let f = two_rows();
    let file = f.path("a-file");
    std::fs::write(&file, b"x").expect("write");
    let r = build_into(&f, &file, &[]);
    assert_eq!(r.status.code(), Some(1), "{}", stderr(&r));
    assert!(stderr(&r).contains("is a file"), "{}", stderr(&r));
    assert_eq!(std::fs::read(&file).expect("kept"), b"x");
}
