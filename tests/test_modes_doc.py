"""docs/modes.md agrees with the mode table the vehicle flies by (autopilot/modes.py)."""

from pathlib import Path

from cvpp_sitl.autopilot.modes import MODES, markdown_table
from cvpp_sitl.autopilot.vocabulary import CopterMode

DOC = Path(__file__).resolve().parent.parent / "docs" / "modes.md"


def test_the_mode_table_in_the_docs_is_current():
    text = DOC.read_text(encoding="utf-8")
    assert markdown_table() in text, "docs/modes.md is stale: run python scripts/gen_modes_doc.py"


def test_every_arducopter_mode_has_a_row_and_qgroundcontrols_22_are_covered():
    table = markdown_table()
    for mode in CopterMode:
        assert f"| {int(mode)} | {mode.name} |" in table
    # QGroundControl's ArduCopter list (ArduCopterFirmwarePlugin): 22 modes, all in the table
    qgc = ["STABILIZE", "ACRO", "ALT_HOLD", "AUTO", "GUIDED", "LOITER", "RTL", "CIRCLE", "LAND",
           "DRIFT", "SPORT", "FLIP", "AUTOTUNE", "POSHOLD", "BRAKE", "THROW", "AVOID_ADSB",
           "GUIDED_NOGPS", "SMART_RTL", "FLOWHOLD", "FOLLOW", "ZIGZAG"]
    assert all(CopterMode[name] in MODES for name in qgc)
    flown = [m.name for m, info in MODES.items() if info.supported]
    assert len([m for m in qgc if m in flown]) == 15  # of QGroundControl's 22
