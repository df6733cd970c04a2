// Screenshots of the dashboard pages of a running coordinator, for the README:
//   node screenshots.mjs http://127.0.0.1:8080 SWEEP_ID OUT_DIR
// (the browser test makes its own screenshots; this one is for a real, finished demo run).
import { chromium } from 'playwright-core';

const [base, sweep, out] = process.argv.slice(2);
if (!base || !sweep || !out) {
  console.error('usage: node screenshots.mjs BASE_URL SWEEP_ID OUT_DIR');
  process.exit(2);
}
const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM || '/usr/bin/chromium',
  headless: true,
  args: ['--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run', '--disable-background-networking', '--disable-component-update', '--disable-sync'],
});
const page = await browser.newPage({ viewport: { width: 1440, height: 1000 } });
for (const [name, hash] of [['overview', '#/overview'], ['sweep', `#/sweep/${sweep}`], ['tables', `#/tables/${sweep}`], ['flight', `#/flight/${sweep}`]]) {
  await page.goto(`${base}/${hash}`);
  await page.waitForTimeout(2500);
  await page.screenshot({ path: `${out}/${name}.png`, fullPage: false });
  console.log(`${out}/${name}.png`);
}
await browser.close();
