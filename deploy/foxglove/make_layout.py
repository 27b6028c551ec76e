"""Writes ``setloc-layout.json`` (this folder): the Foxglove layout for setloc's channels, built with
foxglove-sdk's layout types — a 3D panel (map, domains, truth), a Map panel (WGS-84 track of the
estimate and the truth) and a Plot panel (HPE against HPL), for vehicle ``car1``.

    python deploy/foxglove/make_layout.py [--vehicle car1]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import foxglove.layouts as fl


def layout(vehicle: str) -> fl.Layout:
    v = f"/setloc/{vehicle}"
    shown = fl.BaseRendererSceneUpdateTopicSettings(visible=True)
    three_d = fl.ThreeDeePanel(
        title="confidence domain (height: heading)",
        config=fl.ThreeDeeConfig(
            follow_tf="enu",
            topics={
                "/setloc/map": shown,
                f"{v}/domain": shown,
                f"{v}/domain/robust": shown,
                f"{v}/cpf/domain": fl.BaseRendererSceneUpdateTopicSettings(visible=False),
                f"{v}/truth": fl.BaseRendererPoseTopicSettings(visible=True),
                f"{v}/estimate": fl.BaseRendererPoseTopicSettings(visible=True),
            },
        ),
    )
    street_map = fl.MapPanel(
        title="track (WGS-84)",
        config=fl.MapConfig(
            follow_topic=f"{v}/location",
            zoom_level=18,
            topic_colors={f"{v}/location": "#1f77b4", f"{v}/truth/location": "#d62728"},
        ),
    )
    plot = fl.PlotPanel(
        title="HPE vs HPL",
        config=fl.PlotConfig(
            paths=[
                fl.PlotSeries(value=f"{v}/levels.hpl", label="HPL (m)"),
                fl.PlotSeries(value=f"{v}/levels.hpe", label="HPE (m)"),
                fl.PlotSeries(value=f"{v}/robust/levels.hpl", label="HPL robust (m)"),
            ],
        ),
    )
    return fl.Layout(
        content=fl.SplitContainer(
            direction="row",
            items=[
                fl.SplitItem(proportion=2, content=three_d),
                fl.SplitItem(
                    proportion=1,
                    content=fl.SplitContainer(
                        direction="column",
                        items=[
                            fl.SplitItem(proportion=1, content=street_map),
                            fl.SplitItem(proportion=1, content=plot),
                        ],
                    ),
                ),
            ],
        )
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicle", default="car1")
    ap.add_argument("--out", default=str(Path(__file__).with_name("setloc-layout.json")))
    args = ap.parse_args()
    text = json.dumps(json.loads(layout(args.vehicle).to_json()), indent=2) + "\n"
    Path(args.out).write_text(text)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
