"""The operator page's layout holds on a laptop, a tablet and a phone: nothing is wider than
the window, no control sticks out of its card, and the 3-D scene gets two of three columns
on a wide window (viser's panel needs the room). The loop is the runtime test double."""

from __future__ import annotations

import pytest

pytestmark = pytest.mark.browser

#: every element inside a card that ends right of its card (px of slack for rounding)
OVERFLOWING = """() => {
  const out = [];
  for (const card of document.querySelectorAll('main > section')) {
    const right = card.getBoundingClientRect().right + 1;
    for (const e of card.querySelectorAll('*')) {
      const r = e.getBoundingClientRect();
      if (r.width > 0 && r.right > right) out.push(`${card.className} > ${e.tagName}#${e.id}`);
    }
  }
  return out;
}"""


@pytest.mark.parametrize("width_px", [1400, 1000, 700, 400])
def test_nothing_sticks_out_at_any_width(page, width_px):
    page.set_viewport_size({"width": width_px, "height": 900})
    page.wait_for_selector("#wizard button")
    assert page.evaluate("document.documentElement.scrollWidth") <= width_px
    assert page.evaluate(OVERFLOWING) == []


def test_the_scene_takes_two_columns_on_a_wide_window(page):
    page.set_viewport_size({"width": 1400, "height": 900})
    widths = page.evaluate("""() => Object.fromEntries([...document.querySelectorAll(
        'main > section')].map(e => [e.classList[1], e.getBoundingClientRect().width]))""")
    assert widths["scene"] > 1.9 * widths["preview"]
    page.set_viewport_size({"width": 700, "height": 900})
    widths = page.evaluate("""() => Object.fromEntries([...document.querySelectorAll(
        'main > section')].map(e => [e.classList[1], e.getBoundingClientRect().width]))""")
    assert widths["scene"] == pytest.approx(widths["preview"], abs=1)
