// Open a log in a locally served Lichtblick web build, import a layout, screenshot its panels.
// usage: node lichtblick_screenshot.cjs APP_URL MCAP_URL LAYOUT.json OUT.png
// (playwright-core from npm drives the system chromium; docs/foxglove.md says how the app was
// built and served, and what this showed on 2026-12-23)
const { chromium } = require("playwright-core");
const fs = require("fs");

(async () => {
  const [app, mcapUrl, layout, out] = process.argv.slice(2);
  const browser = await chromium.launch({ executablePath: process.env.CHROMIUM || "/usr/bin/chromium",
    args: ["--no-sandbox", "--disable-gpu"] });
  const page = await browser.newPage({ viewport: { width: 1600, height: 1000 } });
  const text = fs.readFileSync(layout, "utf8");
  // "Import from file..." asks through the File System Access API: answer with the layout
  await page.addInitScript((t) => {
    window.showOpenFilePicker = async () => [{ kind: "file", name: "layout.json",
      getFile: async () => new File([t], "layout.json", { type: "application/json" }) }];
  }, text);
  await page.goto(`${app}/?ds=remote-file&ds.url=${encodeURIComponent(mcapUrl)}`);
  await page.waitForTimeout(7000);  // the app and the file's summary
  await page.getByText("Layouts", { exact: true }).first().click();
  await page.waitForTimeout(800);
  await page.getByText("Import from file…").first().click();
  await page.waitForTimeout(25000);  // the Plot panels preload the whole file, block by block
  await page.screenshot({ path: out });
  const lines = (await page.evaluate(() => document.body.innerText)).split("\n");
  console.log(lines.filter((l) => /Unsupported|Error in topic/.test(l)).length, "schema error lines");
  await browser.close();
})().catch((e) => { console.error(e); process.exit(1); });
