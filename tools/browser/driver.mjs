// A small line-protocol driver around playwright-core for MPAR's browser tests and bench.
// Reads one JSON command per line on stdin, answers one JSON line on stdout:
//   {"op": "launch", "width": 1280, "height": 720, "executablePath": "/usr/bin/chromium"}
//   {"op": "goto", "url": "..."}          {"op": "eval", "expr": "window.mpar"}
//   {"op": "wait", "expr": "...", "timeout_ms": 5000}
//   {"op": "click", "x": 10, "y": 10}     {"op": "screenshot", "path": "/tmp/a.png"}
//   {"op": "quit"}
// Answers: {"ok": true, "value": ...} or {"ok": false, "error": "..."}.
import { createInterface } from "node:readline";
import { mkdtempSync, rmSync } from "node:fs";
import { tmpdir } from "node:os";
import { join } from "node:path";
import { chromium } from "playwright-core";

const FLAGS = [
  "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
  "--disable-background-networking", "--disable-component-update", "--disable-sync",
  "--autoplay-policy=no-user-gesture-required", "--force-device-scale-factor=1",
];

let context = null, page = null, profile = null;
const logs = [];

async function handle(cmd) {
  switch (cmd.op) {
    case "launch": {
      profile = mkdtempSync(join(tmpdir(), "mpar-chromium-"));
      context = await chromium.launchPersistentContext(profile, {
        executablePath: cmd.executablePath || "/usr/bin/chromium",
        headless: true,
        args: FLAGS,
        viewport: { width: cmd.width || 1280, height: cmd.height || 720 },
        timeout: 30000,
      });
      page = context.pages()[0] || (await context.newPage());
      page.on("console", (m) => { if (logs.length < 200) logs.push(m.type() + ": " + m.text()); });
      page.on("pageerror", (e) => { if (logs.length < 200) logs.push("pageerror: " + e.message); });
      return context.browser() ? context.browser().version() : "persistent";
    }
    case "goto": {
      const r = await page.goto(cmd.url, { waitUntil: "load", timeout: cmd.timeout_ms || 15000 });
      return r ? r.status() : null;
    }
    case "eval":
      return await page.evaluate(cmd.expr);
    case "wait": {
      // Polls with page.evaluate (CDP evaluation) rather than waitForFunction, which needs eval()
      // in the page and so would be refused by the page's Content-Security-Policy.
      const deadline = Date.now() + (cmd.timeout_ms || 10000);
      for (;;) {
        const v = await page.evaluate(cmd.expr);
        if (v) return v;
        if (Date.now() > deadline) throw new Error("timed out waiting for " + cmd.expr);
        await new Promise((r) => setTimeout(r, 50));
      }
    }
    case "click":
      await page.mouse.click(cmd.x || 10, cmd.y || 10);
      return true;
    case "screenshot":
      await page.screenshot({ path: cmd.path, timeout: cmd.timeout_ms || 15000 });
      return cmd.path;
    case "logs":
      return logs.slice();
    case "quit":
      if (context) await context.close();
      if (profile) rmSync(profile, { recursive: true, force: true });
      context = null;
      return true;
    default:
      throw new Error("unknown op " + cmd.op);
  }
}

const rl = createInterface({ input: process.stdin });
for await (const line of rl) {
  if (!line.trim()) continue;
  let cmd;
  try {
    cmd = JSON.parse(line);
    const value = await handle(cmd);
    process.stdout.write(JSON.stringify({ ok: true, value: value === undefined ? null : value }) + "\n");
  } catch (e) {
    process.stdout.write(JSON.stringify({ ok: false, error: String(e && e.message ? e.message : e).split("\n")[0] }) + "\n");
  }
  if (cmd && cmd.op === "quit") break;
}
if (context) await context.close().catch(() => {});
if (profile) rmSync(profile, { recursive: true, force: true });
process.exit(0);
