"""`make demo`: the main job end to end on the embedded default.

Until the pipeline lands this prints the ETCL table for the paper's objects (step 1).
"""

from __future__ import annotations

from app.cli import app


def main() -> None:
    app(["presets", "table", "--law", "paper"], standalone_mode=False)


if __name__ == "__main__":
    main()
