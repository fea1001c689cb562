"""The eval report page (pipeline.eval.report) on hand-made metrics records."""

from __future__ import annotations

from pipeline.eval.report import report_html


def _metrics(**changes) -> dict:
    m = {
        "preset": "fast",
        "run_dir": "/runs/a&b",
        "train_seconds": 61.0,
        "steps": 400,
        "summary": {
            "psnr": 27.5,
            "ssim": 0.912345,
            "lpips": None,
            "depth_abs_rel": 0.01234,
            "mask_iou": None,
            "n_views": 1,
            "image_size": [64, 48],
            "render_s_median": 0.25,
        },
        "views": [
            {
                "name": "images/<r_000>.png",
                "psnr": 27.5,
                "ssim": 0.912345,
                "render_s": 0.25,
                "image": "views/<r_000>.png",
            }
        ],
        "protocol": {"psnr": "-10 log10(MSE)", "frames": ["a.png", "b.png"]},
        "stages": {
            "train": {"preset": "fast", "steps": 400, "n_params": 1234, "precision": "fp32"}
        },
        "machine": {"cpu": "Test CPU", "cpu_count": 2},
    }
    m.update(changes)
    return m


def test_report_shows_the_headline_and_escapes_every_value():
    page = report_html(_metrics(), has_plot=False)
    assert "Test PSNR <b>27.50 dB</b>, SSIM <b>0.912</b>, LPIPS &mdash;," in page  # absent: a dash
    assert "depth abs-rel 0.0123, mask IoU &mdash; over 1 views" in page
    assert "images/&lt;r_000&gt;.png" in page and "<r_000>" not in page
    assert "run: /runs/a&amp;b; machine: Test CPU, 2 cores" in page
    assert "<li><b>frames</b>: a.png, b.png</li>" in page  # lists joined
    assert "<td>eval</td><td>1 test views at 64x48</td>" in page
    assert "<script" not in page and "http" not in page  # static, self-contained
    assert "Decisions from the data" not in page and "tradeoff.png" not in page


def test_report_adds_the_lineage_decisions_and_plot_when_present():
    stages = {
        "synth": {
            "scene": "glossy",
            "variant": "llvm_ad_rgb",
            "config": {"res": 64},
            "timings": {"total_s": 12.0, "render_s_per_view_median": 0.5},
        },
        "pose": {
            "n_registered": 39,
            "n_views": 40,
            "config": {"mapper": "global"},
            "timings": {"total_s": 5.0},
            "truth": {
                "n_correct": 38,
                "rotation_error_deg": {"mean": 0.2, "max": 1.5},
                "centre_error": {"mean": 0.01},
            },
        },
        "train": {
            "preset": "fast",
            "decisions": [
                {"name": "view_dependence", "value": False, "reason": "no glossy <material>"}
            ],
        },
    }
    page = report_html(_metrics(stages=stages), has_plot=True)
    assert (
        "<td>synth</td><td>scene glossy, llvm_ad_rgb" in page
        and "12.0 s total, 0.50 s/view" in page
    )
    assert "39/40 registered, 38 correct; rotation error mean 0.200 / max 1.500 deg" in page
    assert "&quot;global&quot; mapper" in page
    assert "<b>view_dependence</b> = False: no glossy &lt;material&gt;" in page
    assert "<img src='tradeoff.png'" in page
