//! The annotation importers: the first byte picks COCO JSON, Pascal VOC XML, CVAT XML or a YOLO
//! labels file (with a data.yaml and its image); the rest is that file. Import folders are laid
//! out as each tool writes them.
#![no_main]
#[path = "common.rs"]
mod common;
use libfuzzer_sys::fuzz_target;
use vpd_label::Format;

/// An 8 x 6 grey PNG, for the YOLO label file to sit beside.
const PNG: &[u8] = &[
    0x89, 0x50, 0x4e, 0x47, 0x0d, 0x0a, 0x1a, 0x0a, 0x00, 0x00, 0x00, 0x0d, 0x49, 0x48, 0x44, 0x52, 0x00,
    0x00, 0x00, 0x08, 0x00, 0x00, 0x00, 0x06, 0x08, 0x00, 0x00, 0x00, 0x00, 0x4e, 0x17, 0x5d, 0xc5, 0x00,
    0x00, 0x00, 0x0e, 0x49, 0x44, 0x41, 0x54, 0x78, 0x9c, 0x63, 0x60, 0xc0, 0x0b, 0x18, 0x70, 0x01, 0x00,
    0x00, 0x30, 0x00, 0x01, 0x9f, 0xfb, 0x0c, 0x1a, 0x00, 0x00, 0x00, 0x00, 0x49, 0x45, 0x4e, 0x44, 0xae,
    0x42, 0x60, 0x82,
];

fuzz_target!(|data: &[u8]| {
    let Some((&pick, file)) = data.split_first() else {
        return;
    };
    let dir = common::scratch();
    let root = dir.join("set");
    let format = match pick % 4 {
        0 => {
            common::write(&root.join("annotations/instances_train.json"), file);
            common::write(&root.join("images/train/a.png"), PNG);
            Format::Coco
        }
        1 => {
            common::write(&root.join("Annotations/a.xml"), file);
            common::write(&root.join("JPEGImages/a.png"), PNG);
            Format::Voc
        }
        2 => {
            common::write(&root.join("annotations.xml"), file);
            common::write(&root.join("images/a.png"), PNG);
            Format::Cvat
        }
        _ => {
            // Half the inputs fuzz the class names, half the labels file.
            if pick & 4 == 0 {
                common::write(&root.join("data.yaml"), file);
                common::write(&root.join("labels/train/a.txt"), b"0 0.5 0.5 0.25 0.25\n");
            } else {
                common::write(&root.join("data.yaml"), b"names: [car, person]\n");
                common::write(&root.join("labels/train/a.txt"), file);
            }
            common::write(&root.join("images/train/a.png"), PNG);
            Format::Yolo
        }
    };
    if let Ok(imported) = vpd_label::formats::read(format, &root) {
        // A name that leaves the folder must have been refused.
        for im in &imported.dataset.images {
            if let Some(p) = &im.path {
                assert!(p.starts_with(&root), "{} outside {}", p.display(), root.display());
            }
        }
    }
});
