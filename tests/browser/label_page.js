// Drives the `vpd label serve` page in headless Chromium (Playwright, Debian's browser; nothing
// downloaded): draws a box with the mouse, reloads, finds it; moves it, deletes it with the
// keyboard, undoes, accepts the frame (merging one object's boxes), navigates with n/p. Prints one JSON line of what it saw.
// Usage: node label_page.js URL   (NODE_PATH must reach playwright-core)
"use strict";
const { chromium } = require("playwright-core");

const url = process.argv[2];
const userDataDir = process.argv[3];

async function main() {
  const ctx = await chromium.launchPersistentContext(userDataDir, {
    executablePath: process.env.CHROMIUM || "/usr/bin/chromium",
    headless: true,
    args: ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
      "--disable-background-networking", "--disable-component-update", "--disable-sync"],
  });
  const out = {};
  try {
    const page = ctx.pages()[0] || (await ctx.newPage());
    const errors = [];
    page.on("pageerror", (e) => errors.push(String(e)));
    const requests = [];
    page.on("request", (r) => requests.push(r.url()));
    await page.goto(url);
    await page.waitForSelector("body[data-ready='1']");
    const idle = () => page.waitForFunction(() => document.body.dataset.busy === "0" || document.body.dataset.busy === undefined);
    out.image = Number(await page.getAttribute("body", "data-image"));
    out.before = await page.locator("#boxlist li").count();
    // Where the page put each box's label (checked against the boxes by the caller).
    out.labels = await page.evaluate(() => window.vpdLabels);
    const first = await page.evaluate(async (id) => (await fetch(`/api/images/${id}`)).json(), out.image);
    out.boxes = first.boxes;
    out.scale = (await page.locator("#cv").boundingBox()).width / first.image.width;

    // Draw: drag over a free part of the frame (no box within 4 px, room to move it right).
    const info = await page.evaluate(async (id) => (await fetch(`/api/images/${id}`)).json(), out.image);
    const W = info.image.width, H = info.image.height, bw = 28, bh = 22;
    const free = (x, y) => info.boxes.every((b) => x + bw + 14 < b.x || x - 4 > b.x + b.w || y + bh + 4 < b.y || y - 4 > b.y + b.h);
    let fx = -1, fy = -1;
    for (let y = 2; y + bh < H && fx < 0; y += 6) for (let x = 2; x + bw + 14 < W; x += 6) if (free(x, y)) { fx = x; fy = y; break; }
    if (fx < 0) throw new Error("no free area on the frame to draw in");
    out.drawn_at = [fx, fy, bw, bh];
    await page.fill("#cls", "pedestrian");
    const r = await page.locator("#cv").boundingBox();
    const scale = r.width / W;
    const at = (x, y) => [r.x + x * scale, r.y + y * scale];
    await page.mouse.move(...at(fx, fy));
    await page.mouse.down();
    await page.mouse.move(...at(fx + bw / 2, fy + bh / 2), { steps: 5 });
    await page.mouse.move(...at(fx + bw, fy + bh), { steps: 5 });
    await page.mouse.up();
    await page.waitForFunction((n) => document.querySelectorAll("#boxlist li").length === n + 1, out.before);
    await idle();
    out.after_draw = await page.locator("#boxlist li").count();
    const drawn = page.locator("#boxlist li[data-source='person']");
    out.drawn_id = Number(await drawn.first().getAttribute("data-id"));
    out.drawn_text = await drawn.first().innerText();

    // Reload: the box is still there (it was stored, not kept in the page).
    await page.reload();
    await page.waitForSelector("body[data-ready='1']");
    out.image_after_reload = Number(await page.getAttribute("body", "data-image"));
    out.after_reload = await page.locator("#boxlist li").count();
    out.found_after_reload = await page.locator(`#boxlist li[data-id='${out.drawn_id}']`).count();

    // Move it by dragging its inside 10 px right.
    const r2 = await page.locator("#cv").boundingBox();
    const at2 = (x, y) => [r2.x + x * scale, r2.y + y * scale];
    await page.mouse.move(...at2(fx + bw / 2, fy + bh / 2));
    await page.mouse.down();
    await page.mouse.move(...at2(fx + bw / 2 + 10, fy + bh / 2), { steps: 5 });
    await page.mouse.up();
    await page.waitForFunction(() => /box \d+ saved/.test(document.getElementById("status").textContent));
    await idle();

    // Keyboard: Delete removes the selected box, u brings it back.
    await page.locator(`#boxlist li[data-id='${out.drawn_id}']`).click();
    await page.keyboard.press("Delete");
    await page.waitForFunction((id) => !document.querySelector(`#boxlist li[data-id='${id}']`), out.drawn_id);
    await idle();
    out.after_delete = await page.locator("#boxlist li").count();
    await page.keyboard.press("u");
    await page.waitForFunction((id) => !!document.querySelector(`#boxlist li[data-id='${id}']`), out.drawn_id);
    await idle();
    out.after_undo = await page.locator("#boxlist li").count();

    // Resize: drag the selected box's bottom-right corner 6 px further out.
    await page.locator(`#boxlist li[data-id='${out.drawn_id}']`).click();
    const mine = (await page.evaluate(async (id) => (await fetch(`/api/images/${id}`)).json(), out.image)).boxes.find((b) => b.id === out.drawn_id);
    const r3 = await page.locator("#cv").boundingBox();
    const at3 = (x, y) => [r3.x + x * scale, r3.y + y * scale];
    await page.mouse.move(...at3(mine.x + mine.w, mine.y + mine.h));
    await page.mouse.down();
    await page.mouse.move(...at3(mine.x + mine.w + 6, mine.y + mine.h + 6), { steps: 5 });
    await page.mouse.up();
    await page.waitForFunction(() => /box \d+ saved/.test(document.getElementById("status").textContent));
    await idle();
    // Change class: type it, leave the field (Escape), press c.
    await page.fill("#cls", "cyclist");
    await page.locator("#cls").press("Escape");
    await page.keyboard.press("c");
    await page.waitForFunction(() => /is now cyclist/.test(document.getElementById("status").textContent));
    await idle();
    out.final_text = await page.locator(`#boxlist li[data-id='${out.drawn_id}']`).innerText();

    // Accept the frame with a: the model's boxes of the ground truth's objects are merged into
    // them, so the list loses them and no two boxes of one class overlap by IoU > 0.5 any more.
    const iou = (a, b) => {
      const iw = Math.min(a.x + a.w, b.x + b.w) - Math.max(a.x, b.x), ih = Math.min(a.y + a.h, b.y + b.h) - Math.max(a.y, b.y);
      return iw <= 0 || ih <= 0 ? 0 : (iw * ih) / (a.w * a.h + b.w * b.h - iw * ih);
    };
    const pairs = (bs) => bs.reduce((n, a, i) => n + bs.slice(i + 1).filter((b) => b.class_name === a.class_name && iou(a, b) > 0.5).length, 0);
    const boxesNow = async () => (await page.evaluate(async (id) => (await fetch(`/api/images/${id}`)).json(), out.image)).boxes;
    const pre = await boxesNow();
    out.pairs_before_accept = pairs(pre);
    out.boxes_before_accept = await page.locator("#boxlist li").count();
    await page.keyboard.press("a");
    await page.waitForFunction(() => /frame \d+ accepted/.test(document.getElementById("status").textContent));
    await page.waitForFunction(() => /frames reviewed [1-9]/.test(document.getElementById("progress").textContent));
    await idle();
    out.progress = await page.locator("#progress").innerText();
    out.boxes_after_accept = await page.locator("#boxlist li").count();
    out.pairs_after_accept = pairs(await boxesNow());
    await page.keyboard.press("n");
    await page.waitForFunction((id) => Number(document.body.dataset.image) !== id, out.image);
    out.next_image = Number(await page.getAttribute("body", "data-image"));
    await page.keyboard.press("p");
    await page.waitForFunction((id) => Number(document.body.dataset.image) === id, out.image);
    out.back_image = Number(await page.getAttribute("body", "data-image"));

    // The unreviewed filter no longer lists the accepted frame.
    await page.selectOption("#filter", "unreviewed");
    await page.waitForFunction((id) => Number(document.body.dataset.image) !== id, out.image);
    await idle();
    out.unreviewed_first = Number(await page.getAttribute("body", "data-image"));

    out.errors = errors;
    out.foreign_requests = requests.filter((u) => !u.startsWith(url.replace(/\/$/, "")));
  } finally {
    await ctx.close();
  }
  console.log(JSON.stringify(out));
}

main().catch((e) => { console.error(e.stack || String(e)); process.exit(1); });
