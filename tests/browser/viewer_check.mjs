// Drive the holocap viewer in headless Chromium (playwright-core) and report what it shows, as JSON.
//
//   node tests/browser/viewer_check.mjs --url http://127.0.0.1:PORT/ [--frames 0,99] [--bones root,head]
//        [--play-ms 800] [--screenshot out.png] [--screenshot-frame 50] [--width 1280] [--height 860]
//
// Prints one JSON object on the last line of stdout: console errors and page errors, failed requests,
// frameCount, cameras, and per requested frame the bones' world positions, the morph weights, the
// videos' currentTime next to the viewer's expected times, and pixel statistics of the canvas.
// It asserts nothing: tests/test_viewer.py does. Chromium: /usr/bin/chromium (or $HOLOCAP_CHROMIUM);
// playwright-core from $HOLOCAP_NODE_MODULES or the checkout's node_modules. The network is not needed.

import fs from 'node:fs';
import os from 'node:os';
import path from 'node:path';
import { createRequire } from 'node:module';
import { fileURLToPath } from 'node:url';

const here = path.dirname(fileURLToPath(import.meta.url));
const nodeModules = process.env.HOLOCAP_NODE_MODULES || path.resolve(here, '..', '..', 'node_modules');
const { chromium } = createRequire(path.join(nodeModules, 'index.js'))('playwright-core');

function options(argv) {
  const result = { frames: '0', bones: '', playMs: 0, width: 1280, height: 860 };
  for (let i = 0; i < argv.length; i += 2) {
    const key = argv[i].replace(/^--/, '').replace(/-(\w)/g, (_, c) => c.toUpperCase());
    result[key] = argv[i + 1];
  }
  if (!result.url) throw new Error('--url is required');
  return result;
}

const args = options(process.argv.slice(2));
const report = { errors: [], warnings: [], failedRequests: [], frames: [] };
const userData = fs.mkdtempSync(path.join(os.tmpdir(), 'holocap-viewer-chromium-'));
let context;
try {
  context = await chromium.launchPersistentContext(userData, {
    executablePath: process.env.HOLOCAP_CHROMIUM || '/usr/bin/chromium',
    headless: true,
    viewport: { width: Number(args.width), height: Number(args.height) },
    args: ['--headless', '--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
      '--disable-background-networking', '--disable-component-update', '--disable-sync',
      '--autoplay-policy=no-user-gesture-required'],
  });
  const page = context.pages()[0] || await context.newPage();
  page.on('console', (message) => {
    if (message.type() === 'error') report.errors.push(message.text());
    if (message.type() === 'warning') report.warnings.push(message.text());
  });
  page.on('pageerror', (error) => report.errors.push(`page error: ${error.message}`));
  // Aborted attempts are judged at the end: the browser aborts video range requests it no longer
  // needs and retries a request whose keep-alive connection the server closed (seen on a loaded
  // machine for capture.glb); what counts is a resource that never arrives.
  const aborted = [];
  const delivered = new Set();
  page.on('requestfailed', (request) => {
    const failure = request.failure();
    const text = failure && failure.errorText;
    if (text === 'net::ERR_ABORTED') {
      if (request.resourceType() !== 'media') aborted.push(request.url());
    } else {
      report.failedRequests.push(`${request.url()}: ${text}`);
    }
  });
  page.on('response', (response) => {
    if (response.status() >= 400) report.failedRequests.push(`${response.url()}: HTTP ${response.status()}`);
    else delivered.add(response.url());
  });
  await page.goto(args.url, { waitUntil: 'load' });
  await page.waitForFunction(() => window.holocapViewer && (window.holocapViewer.ready || window.holocapViewer.error),
    null, { timeout: 60000 });
  Object.assign(report, await page.evaluate(() => {
    const v = window.holocapViewer;
    return { ready: v.ready, error: v.error, frameCount: v.frameCount, cameras: v.cameras, videos: v.videos };
  }));
  if (report.ready) {
    const bones = args.bones ? args.bones.split(',') : [];
    for (const frame of String(args.frames).split(',').map(Number)) {
      report.frames.push(await page.evaluate(async ({ frame, bones }) => {
        const v = window.holocapViewer;
        const shown = await v.setFrame(frame);
        return {
          frame: shown,
          bones: Object.fromEntries(bones.map((name) => [name, v.boneWorldPosition(name)])),
          morphWeights: v.morphWeights(),
          videoTimes: v.videoTimes(),
          expectedVideoTimes: v.expectedVideoTimes(shown),
          pixels: v.pixelStats(),
        };
      }, { frame, bones }));
    }
    if (Number(args.playMs) > 0) {
      report.play = await page.evaluate(async (ms) => {
        const v = window.holocapViewer;
        await v.setFrame(0);
        const before = v.videoTimes();
        v.play();
        await new Promise((resolve) => setTimeout(resolve, ms));
        const result = { frame: v.frame, playing: v.playing, before, after: v.videoTimes() };
        v.pause();
        return result;
      }, Number(args.playMs));
    }
    if (args.screenshot) {
      if (args.screenshotFrame !== undefined) {
        await page.evaluate((frame) => window.holocapViewer.setFrame(frame), Number(args.screenshotFrame));
      }
      await page.waitForTimeout(300); // let the video elements paint their seeked frames
      await page.screenshot({ path: args.screenshot });
      report.screenshot = args.screenshot;
    }
  }
  for (const url of aborted) {
    if (!delivered.has(url)) report.failedRequests.push(`${url}: net::ERR_ABORTED, never delivered`);
  }
} finally {
  if (context) await context.close();
  fs.rmSync(userData, { recursive: true, force: true });
}
console.log(JSON.stringify(report));
