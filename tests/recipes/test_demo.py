"""make demo: the shipped TEST policy and the demonstrator on the same states, a video and a touch plot."""

from recipes import demo


def test_demo_compares_the_shipped_policy_with_the_demonstrator(tmp_path, capsys):
    table = demo.main(["--episodes", "1", "--results-dir", str(tmp_path), "--quiet"])
    rows = table.splitlines()
    assert rows[0].startswith("| Method (Square Table / Stool) | AR")
    assert rows[2].startswith("| TEST (Ours) |") and rows[3].startswith("| Heuristic Policy | 1.00 ± 0.00")
    assert {p.name for p in tmp_path.iterdir()} >= {"tactile_square_table.png", "tactile_stool.png"}
    assert [p.suffix for p in tmp_path.glob("test_stool.*")] in ([".mp4"], [".gif"])  # the video
    out = capsys.readouterr().out
    assert "Assembled episodes (median steps):" in out and "  stool: TEST " in out
    assert "python -m recipes.reproduce" in out and "python -m recipes.from_scratch" in out
