// The review page at a real camera size: a 1920x1080 frame in a 1400x900 window, in headless
// Chromium. Checks fit to window (no scrolling), wheel and key zoom, pan, labels placed off the
// boxes, class hotkeys, occluded/truncated keys, undo and redo, propagate to the next frame and the
// merge on accept. Prints one JSON line of what it saw.
// Usage: node label_page_tools.js URL PROFILE_DIR   (NODE_PATH must reach playwright-core)
"use strict";
const { chromium } = require("playwright-core");

const url = process.argv[2];
const userDataDir = process.argv[3];

async function main() {
  const ctx = await chromium.launchPersistentContext(userDataDir, {
    executablePath: process.env.CHROMIUM || "/usr/bin/chromium",
    headless: true,
    viewport: { width: 1400, height: 900 },
    args: ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
      "--disable-background-networking", "--disable-component-update", "--disable-sync"],
  });
  const out = {};
  try {
    const page = ctx.pages()[0] || (await ctx.newPage());
    const errors = [];
    page.on("pageerror", (e) => errors.push(String(e)));
    await page.goto(url);
    await page.waitForSelector("body[data-ready='1']");
    const idle = () => page.waitForFunction(() => document.body.dataset.busy === "0" || document.body.dataset.busy === undefined);
    const status = (re) => page.waitForFunction((s) => new RegExp(s).test(document.getElementById("status").textContent), re);
    const api = (path) => page.evaluate(async (p) => (await fetch(p)).json(), path);
    out.image = Number(await page.getAttribute("body", "data-image"));
    const info = await api(`/api/images/${out.image}`);
    out.frame = [info.image.width, info.image.height];

    // Fit: the whole frame in the window, nothing to scroll, the header on one line.
    const fit = await page.evaluate(() => {
      const c = document.getElementById("cv").getBoundingClientRect(), w = document.getElementById("wrap");
      const se = document.scrollingElement;
      return {
        canvas: [c.left, c.top, c.width, c.height],
        page_scrolls: se.scrollWidth > innerWidth || se.scrollHeight > innerHeight,
        wrap_scrolls: w.scrollWidth > w.clientWidth || w.scrollHeight > w.clientHeight,
        header_h: document.querySelector("header").getBoundingClientRect().height,
        list_bottom: document.getElementById("boxlist").getBoundingClientRect().bottom,
        zoom: document.getElementById("zoom").textContent,
      };
    });
    Object.assign(out, { fit });

    // Labels: none over another, none over its own box, none over a box smaller than it.
    out.labels = await page.evaluate(() => window.vpdLabels);
    out.boxes = info.boxes.map((b) => ({ id: b.id, x: b.x, y: b.y, w: b.w, h: b.h, class_name: b.class_name, source: b.source }));
    out.scale = fit.canvas[2] / info.image.width;

    // Zoom: wheel in over the frame's centre, + once more, then f fits again.
    const [cx, cy] = [fit.canvas[0] + fit.canvas[2] / 2, fit.canvas[1] + fit.canvas[3] / 2];
    await page.mouse.move(cx, cy);
    await page.mouse.wheel(0, -300);
    await page.waitForFunction((w) => document.getElementById("cv").width > w * 1.2, fit.canvas[2]);
    out.zoomed_width = await page.evaluate(() => document.getElementById("cv").width);
    await page.keyboard.press("+");
    out.zoomed_width2 = await page.evaluate(() => document.getElementById("cv").width);
    // Pan: shift+drag moves the view.
    const before = await page.evaluate(() => [document.getElementById("wrap").scrollLeft, document.getElementById("wrap").scrollTop]);
    await page.keyboard.down("Shift");
    await page.mouse.move(cx, cy);
    await page.mouse.down();
    await page.mouse.move(cx - 120, cy - 80, { steps: 4 });
    await page.mouse.up();
    await page.keyboard.up("Shift");
    const after = await page.evaluate(() => [document.getElementById("wrap").scrollLeft, document.getElementById("wrap").scrollTop]);
    out.pan = [after[0] - before[0], after[1] - before[1]];
    await page.keyboard.press("f");
    out.refit_width = await page.evaluate(() => document.getElementById("cv").width);

    // Class hotkeys: the class list holds the store's classes; 2 picks the second and, with a
    // box selected, sets its class.
    out.class_list = await page.$$eval("#classlist li", (ls) => ls.map((l) => l.dataset.name));
    const gt = info.boxes.find((b) => b.source === "ground-truth");
    await page.locator(`#boxlist li[data-id='${gt.id}']`).click();
    await page.keyboard.press("2");
    await status("is now");
    await idle();
    const fork = Number(await page.locator("#boxlist li.sel").getAttribute("data-id"));
    out.hotkey_box = await page.evaluate(async (id) => (await (await fetch(`/api/images/${id}`)).json()).boxes, out.image);
    out.hotkey_id = fork;
    out.cls_value = await page.inputValue("#cls");

    // Attributes: o and t toggle them on the selected box.
    await page.keyboard.press("o");
    await status("occluded");
    await idle();
    await page.keyboard.press("t");
    await status("truncated");
    await idle();
    out.attr_box = (await api(`/api/images/${out.image}`)).boxes.find((b) => b.id === fork);
    // Undo takes back the truncated flag, redo puts it back.
    await page.keyboard.press("u");
    await status("^undone");
    await idle();
    out.after_undo = (await api(`/api/images/${out.image}`)).boxes.find((b) => b.id === fork);
    await page.keyboard.press("y");
    await status("^redone");
    await idle();
    out.after_redo = (await api(`/api/images/${out.image}`)).boxes.find((b) => b.id === fork);

    // Accept merges the model's boxes of one object into the ground truth's.
    const iou = (a, b) => {
      const iw = Math.min(a.x + a.w, b.x + b.w) - Math.max(a.x, b.x), ih = Math.min(a.y + a.h, b.y + b.h) - Math.max(a.y, b.y);
      return iw <= 0 || ih <= 0 ? 0 : (iw * ih) / (a.w * a.h + b.w * b.h - iw * ih);
    };
    const pairs = (bs) => bs.reduce((n, a, i) => n + bs.slice(i + 1).filter((b) => b.class_name === a.class_name && iou(a, b) > 0.5).length, 0);
    out.pairs_before_accept = pairs((await api(`/api/images/${out.image}`)).boxes);
    await page.keyboard.press("a");
    await status("accepted");
    await idle();
    out.pairs_after_accept = pairs((await api(`/api/images/${out.image}`)).boxes);

    // Propagate: N copies the selected box onto the next frame and shows it there, selected.
    out.boxes_next_before = (await api(`/api/images/${out.image + 1}`)).boxes;
    await page.locator(`#boxlist li[data-id='${fork}']`).click();
    await page.keyboard.press("N");
    await page.waitForFunction((id) => Number(document.body.dataset.image) !== id, out.image);
    await idle();
    out.next_image = Number(await page.getAttribute("body", "data-image"));
    out.propagated_id = Number(await page.locator("#boxlist li.sel").getAttribute("data-id"));
    out.propagated = (await api(`/api/images/${out.next_image}`)).boxes.find((b) => b.id === out.propagated_id);

    // Interpolate: propagate once more, move that copy 30 px right and accept it (a keyframe),
    // then I fills the frame between with the box half-way.
    await page.keyboard.press("N");
    await page.waitForFunction((id) => Number(document.body.dataset.image) !== id, out.next_image);
    await idle();
    out.third_image = Number(await page.getAttribute("body", "data-image"));
    const third = Number(await page.locator("#boxlist li.sel").getAttribute("data-id"));
    const moved = await page.evaluate(async ([id, x]) => (await fetch(`/api/boxes/${id}`, {
      method: "PATCH", headers: { "Content-Type": "application/json" }, body: JSON.stringify({ x: x + 30 }) })).json(), [third, out.propagated.x]);
    await page.keyboard.press("p");
    await page.waitForFunction((id) => Number(document.body.dataset.image) !== id, out.third_image);
    await page.keyboard.press("n");
    await page.waitForFunction((id) => Number(document.body.dataset.image) === id, out.third_image);
    await idle();
    await page.locator(`#boxlist li[data-id='${moved.id}']`).click();
    await page.keyboard.press("I");
    await status("1 boxes interpolated");
    await idle();
    out.interpolated = (await api(`/api/images/${out.next_image}`)).boxes.find((b) => b.id === out.propagated_id);
    out.next_image_boxes = (await api(`/api/images/${out.next_image}`)).boxes;
    out.errors = errors;
  } finally {
    await ctx.close();
  }
  console.log(JSON.stringify(out));
}

main().catch((e) => { console.error(e.stack || String(e)); process.exit(1); });
