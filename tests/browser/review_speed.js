// Time per frame of a scripted reviewer on the review page (headless Chromium): on each of N
// frames, accept it (a), wait until the page shows it accepted, go to the next (n), wait for it.
// Prints one JSON line: frames, total_s, ms_per_frame (median and mean).
// Usage: node review_speed.js URL PROFILE_DIR [N]   (NODE_PATH must reach playwright-core)
"use strict";
const { chromium } = require("playwright-core");

async function main() {
  const [url, dir, n = "20"] = process.argv.slice(2);
  const ctx = await chromium.launchPersistentContext(dir, {
    executablePath: process.env.CHROMIUM || "/usr/bin/chromium",
    headless: true,
    viewport: { width: 1400, height: 900 },
    args: ["--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-background-networking"],
  });
  try {
    const page = ctx.pages()[0] || (await ctx.newPage());
    await page.goto(url);
    await page.waitForSelector("body[data-ready='1']");
    const times = [];
    for (let i = 0; i < Number(n); i++) {
      const id = Number(await page.getAttribute("body", "data-image"));
      const t0 = Date.now();
      await page.keyboard.press("a");
      await page.waitForFunction((id) => document.getElementById("status").textContent === `frame ${id} accepted`, id);
      await page.waitForFunction(() => document.body.dataset.busy === "0");
      await page.keyboard.press("n");
      await page.waitForFunction((id) => Number(document.body.dataset.image) !== id && document.body.dataset.busy === "0", id);
      times.push(Date.now() - t0);
    }
    const s = [...times].sort((a, b) => a - b);
    console.log(JSON.stringify({ frames: times.length, total_s: times.reduce((a, b) => a + b, 0) / 1000,
      ms_per_frame_median: s[Math.floor(s.length / 2)], ms_per_frame_mean: times.reduce((a, b) => a + b, 0) / times.length }));
  } finally {
    await ctx.close();
  }
}
main().catch((e) => { console.error(e.stack || String(e)); process.exit(1); });
