// Opens a static report page (`haptics report view DIR` → DIR/index.html) from file:// in
// Debian's headless Chromium and reports what it rendered: latency rows, plots, counters, the
// eval tables' rows and, per eval figure panel, its non-null values and the coloured pixels on
// its canvas (series are coloured; grid, axes and text are grey or black). Prints one JSON
// line; exits 1 on a page error, a console error or a request for anything but the file. Usage: node report_check.mjs FILE SCREENSHOT.png
import { launch } from "./launch.mjs";
import { pathToFileURL } from "node:url";

const [file, screenshot] = process.argv.slice(2);
const { page, close } = await launch({ width: 1280, height: 1200 });
const result = { file, console_errors: [], requests: [] };
try {
  page.on("console", (m) => { if (m.type() === "error") result.console_errors.push(m.text()); });
  page.on("pageerror", (e) => result.console_errors.push(String(e)));
  // The page is self-contained: nothing is loaded but the file itself (and data: URLs).
  page.on("request", (r) => { if (r.url() !== pathToFileURL(file).href && !r.url().startsWith("data:")) result.requests.push(r.url()); });
  await page.goto(pathToFileURL(file).href);
  // The page's script ran to its end (every plot is created synchronously).
  await page.waitForFunction(() => document.readyState === "complete" && window.evalPlots !== undefined, null, { timeout: 30000 });
  result.seen = await page.evaluate(() => ({
    latency_rows: document.querySelectorAll("#latency tbody tr").length,
    plots: document.querySelectorAll(".uplot").length,
    counters: document.querySelectorAll("#counters tr").length,
    tables: [...document.querySelectorAll("table.eval-table")].map((t) => ({ id: t.dataset.id, rows: t.tBodies[0].rows.length })),
    figures: document.querySelectorAll("#figures .figure").length,
    panels: window.evalPlots.map(({ figure, panel, plot, values }) => {
      const c = plot.ctx.canvas;
      const px = plot.ctx.getImageData(0, 0, c.width, c.height).data;
      let coloured = 0;
      for (let i = 0; i < px.length; i += 4) {
        if (px[i + 3] > 0 && Math.max(px[i], px[i + 1], px[i + 2]) - Math.min(px[i], px[i + 1], px[i + 2]) > 60) coloured++;
      }
      return { figure, panel, values, coloured_pixels: coloured };
    }),
  }));
  await page.screenshot({ path: screenshot, fullPage: true });
} catch (e) {
  result.error = String(e);
} finally {
  await close();
}
console.log(JSON.stringify(result));
process.exit(result.error || result.console_errors.length || result.requests.length ? 1 : 0);
