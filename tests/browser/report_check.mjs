// Opens a static report page (`haptics report view DIR` → DIR/index.html) from file:// in
// Debian's headless Chromium and checks it renders: latency rows, plots, no console errors.
// Prints one JSON line; exits 1 on a failed check. Usage: node report_check.mjs FILE SCREENSHOT.png
import { chromium } from "playwright-core";
import { mkdtempSync, rmSync } from "node:fs";
import { tmpdir } from "node:os";
import { join } from "node:path";
import { pathToFileURL } from "node:url";

const [file, screenshot] = process.argv.slice(2);
const profile = mkdtempSync(join(tmpdir(), "haptics-chromium-"));
const browser = await chromium.launchPersistentContext(profile, {
  executablePath: process.env.CHROMIUM || "/usr/bin/chromium",
  headless: true,
  viewport: { width: 1280, height: 1200 },
  args: [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
  ],
});
const result = { file, console_errors: [] };
try {
  const page = browser.pages()[0] ?? (await browser.newPage());
  page.on("console", (m) => { if (m.type() === "error") result.console_errors.push(m.text()); });
  page.on("pageerror", (e) => result.console_errors.push(String(e)));
  await page.goto(pathToFileURL(file).href);
  await page.waitForSelector("#hdr-plots .uplot", { timeout: 30000 });
  result.seen = await page.evaluate(() => ({
    latency_rows: document.querySelectorAll("#latency tbody tr").length,
    plots: document.querySelectorAll(".uplot").length,
    counters: document.querySelectorAll("#counters tr").length,
  }));
  await page.screenshot({ path: screenshot, fullPage: true });
} catch (e) {
  result.error = String(e);
} finally {
  await browser.close();
  rmSync(profile, { recursive: true, force: true });
}
console.log(JSON.stringify(result));
process.exit(result.error || result.console_errors.length ? 1 : 0);
