// Opens the live view in Debian's headless Chromium (playwright-core, no browser download) and
// checks it works: the force plot's data advance, the latency table fills in, a thumbnail is
// drawn, no console errors. Prints one JSON line with what it saw; exits 1 on a failed check.
// Usage: node view_check.mjs URL SCREENSHOT.png   (CHROMIUM overrides /usr/bin/chromium)
import { launch } from "./launch.mjs";

const [url, screenshot] = process.argv.slice(2);
const { page, close } = await launch({ width: 1280, height: 1400 });
const result = { url, console_errors: [], checks: {} };
try {
  page.on("console", (m) => { if (m.type() === "error") result.console_errors.push(m.text()); });
  page.on("pageerror", (e) => result.console_errors.push(String(e)));
  await page.goto(url);
  const view = () => page.evaluate(() => {
    const s = window.__view;
    const t = s.force.t;
    return {
      ticks: s.ticks, events: s.events, frames: s.frames, latency_rows: s.latencyRows,
      last_t: t.length ? t[t.length - 1] : null, points: t.length,
      cmd_values: s.force.cmd[2].filter((v) => v != null).length,
      sensor_values: s.force.sensor[2].filter((v) => v != null).length,
      plot_points: document.querySelectorAll("#force-plot .u-over").length,
      filled_cells: [...document.querySelectorAll("#latency tbody td")].filter((td) => td.textContent.trim() !== "").length,
      hdr_plots: document.querySelectorAll("#hdr-plots .uplot").length,
      counters: Object.fromEntries([...document.querySelectorAll("#counters tr")].map((r) => [r.cells[0].textContent, r.cells[1].textContent])),
    };
  });
  // Wait (bounded) for the first data and the first latency second, then for the data to move on.
  const waitFor = async (what, ok, seconds) => {
    const deadline = Date.now() + seconds * 1000;
    for (;;) {
      const v = await view();
      if (ok(v)) return v;
      if (Date.now() > deadline) throw new Error(`${what} not within ${seconds} s: ${JSON.stringify(v)}`);
      await page.waitForTimeout(100);
    }
  };
  const first = await waitFor("force data, latency rows and a thumbnail",
    (v) => v.points > 0 && v.latency_rows > 0 && v.filled_cells > 0 && v.frames > 0 && v.hdr_plots > 0, 60);
  const later = await waitFor("the force plot advancing", (v) => v.last_t > first.last_t + 1.0, 30);
  result.checks = { first, later };
  // Let a few more redraws land so the screenshot shows a full window.
  await waitFor("a few seconds of data", (v) => v.last_t > first.last_t + 4.0, 30);
  await page.screenshot({ path: screenshot, fullPage: true });
} catch (e) {
  result.error = String(e);
} finally {
  await close();
}
console.log(JSON.stringify(result));
process.exit(result.error || result.console_errors.length ? 1 : 0);
