import cv2

from egopressure.synth.contact_sheet import write_contact_sheet


def test_contact_sheet_shows_every_camera_and_the_pad(tiny_session, tmp_path):
    out = write_contact_sheet(tiny_session, tmp_path / "sheet.png", tile_width=160)
    img = cv2.imread(str(out))
    assert img is not None
    th = 90
    # 2 sequences x 2 frames, each a label strip + a row of 8 colour + IR + pad tiles.
    assert img.shape[1] == 10 * 160
    assert img.shape[0] == 4 * (22 + th)
    assert img.std() > 20
