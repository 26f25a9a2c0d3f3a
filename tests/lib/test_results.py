"""The result table's rendering: a bone that a stage could not score says so in words."""

from kneenav_pipeline.lib.results import format_result_table, result_table_markdown, row_notes


def _row(bone, **fields):
    return {"session": "s03", "subject": "sub03", "role": "test", "bone": bone, "frames": 20, **fields}


def test_an_unscored_bone_is_flagged_with_the_reason_and_a_scored_one_is_not():
    femur = _row("femur", seg_iou_median=0.9, seg_dice_median=0.95, seg_scored_frames=20, seg_predicted_frames=20,
                 reg_attempted=20, reg_success_rate=0.5, landmarks={"knee_centre": {"geo_err_px_median": 2.0}})
    tibia = _row("tibia", seg_iou_median=0.0, seg_dice_median=0.0, seg_scored_frames=19, seg_predicted_frames=0,
                 reg_attempted=0, reg_skip_reason="bone not in the mask", landmarks={})
    assert row_notes(femur) == ""
    note = row_notes(tibia)
    assert "predicts no pixel of this bone" in note and "none attempted (bone not in the mask)" in note
    assert "landmarks: none scored" in note
    text = format_result_table({"rows": [femur, tibia]})
    lines = text.splitlines()
    assert lines[3].startswith("    (tibia: segmentation: the model predicts no pixel") and len(lines) == 4
    assert "predicts no pixel" in result_table_markdown({"rows": [femur, tibia]})


def test_a_bone_no_frame_shows_and_one_never_accepted_are_told_apart():
    unseen = _row("tibia", seg_scored_frames=0, reg_attempted=0, reg_skip_reason="bone not in the mask")
    refused = _row("femur", seg_scored_frames=20, seg_predicted_frames=20, reg_attempted=12, reg_success_rate=0.0,
                   landmarks={"x": {}})
    assert row_notes(unseen).startswith("segmentation: no frame's reference shows this bone")
    assert row_notes(refused) == "registration: no frame passed the success test"


def test_the_landmark_table_lists_every_known_landmark_of_each_bone():
    from kneenav_pipeline.lib.landmarks.definitions import FEMUR, TIBIA
    from kneenav_pipeline.lib.results import landmark_table_markdown

    table = {"rows": [
        {"session": "s03", "bone": "femur", "frames": 20,
         "landmarks": {"whitesides_line": {"frames": 17, "dl_err_px_median": 7.5, "dl_err_mm_median": 5.9,
                                           "dl_failures": 1, "geo_err_px_median": 2.0, "geo_err_mm_median": None,
                                           "geo_failures": 11}}},
        {"session": "s03", "bone": "tibia", "frames": 20, "landmarks": {}}]}
    md = landmark_table_markdown(table).splitlines()
    assert len(md) == 2 + len(FEMUR) + len(TIBIA)
    line = next(x for x in md if "femur/whitesides_line" in x)
    assert "17 of 20" in line and "7.50 / 5.90" in line and "2.00 / -" in line and "| 11 " in line
    assert sum("not seen" in x for x in md) == len(FEMUR) + len(TIBIA) - 1
