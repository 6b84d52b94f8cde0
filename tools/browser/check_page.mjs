// Opens avatar.viewer pages from file:// in the system's headless Chromium and reports what a
// user would see, as JSON on stdout (tests/test_viewer.py asserts on it).
//
//   node tools/browser/check_page.mjs JOBS.json
//
// JOBS.json: {"chromium": "/usr/bin/chromium", "jobs": [{"name", "kind": "viewer" | "gallery",
//   "html": "/abs/page.html", "out": "/abs/folder", "pose": "arms_up", "morph": "jawOpen",
//   "fullPage": true, "freeze": 0.3, "sortKey": "seconds"}]}
// Each viewer job: waits for window.avatarViewer.ready, screenshots the 3D view, clicks the
// pose button, screenshots again (and the face before/after a morph slider), then the full
// page. Each gallery job: reads the rows, clicks a column header (twice) and reads the order.
// Every request that is not file:, data: or blob: is blocked and reported (the pages must be
// offline); console errors and page errors are reported.
import fs from 'node:fs';
import os from 'node:os';
import path from 'node:path';
import { pathToFileURL } from 'node:url';
import { chromium } from 'playwright-core';

const ARGS = [
  '--headless', '--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
  '--disable-background-networking', '--disable-component-update', '--disable-sync',
  // WebGL without a GPU: ANGLE on SwiftShader (a CPU Vulkan), allowed explicitly.
  '--use-angle=swiftshader', '--enable-unsafe-swiftshader',
];
const LOAD_TIMEOUT_MS = 90_000;

/** Waits for two animation frames in the page (a render after a state change). */
async function frames(page, n = 2) {
  await page.evaluate((count) => new Promise((resolve) => {
    let left = count;
    const step = () => (--left <= 0 ? resolve() : requestAnimationFrame(step));
    requestAnimationFrame(step);
  }), n);
}

/** Opens ``job.html`` in a new page, recording console errors, page errors and requests. */
async function openPage(context, job) {
  const page = await context.newPage();
  const log = { consoleErrors: [], consoleWarnings: [], pageErrors: [], blockedRequests: [] };
  page.on('console', (msg) => {
    if (msg.type() === 'error') log.consoleErrors.push(msg.text());
    else if (msg.type() === 'warning') log.consoleWarnings.push(msg.text());
  });
  page.on('pageerror', (err) => log.pageErrors.push(String(err && err.stack || err)));
  await page.route('**/*', (route) => {
    const url = route.request().url();
    if (/^(file|data|blob):/.test(url)) return route.continue();
    log.blockedRequests.push(url);
    return route.abort();
  });
  await page.goto(pathToFileURL(job.html).href, { waitUntil: 'load', timeout: LOAD_TIMEOUT_MS });
  return { page, log };
}

async function viewerJob(context, job) {
  const { page, log } = await openPage(context, job);
  const started = Date.now();
  await page.waitForFunction(() => window.avatarViewer && (window.avatarViewer.ready || window.avatarViewer.error),
                             null, { timeout: LOAD_TIMEOUT_MS });
  const loadMs = Date.now() - started;
  const state = await page.evaluate(() => {
    const v = window.avatarViewer;
    const canvas = document.querySelector('#viewer-stage canvas');
    let renderer = null;
    const gl = canvas && (canvas.getContext('webgl2') || canvas.getContext('webgl'));
    if (gl) {
      const ext = gl.getExtension('WEBGL_debug_renderer_info');
      renderer = ext ? gl.getParameter(ext.UNMASKED_RENDERER_WEBGL) : gl.getParameter(gl.RENDERER);
    }
    const hidden = (sel) => { const el = document.querySelector(sel); return !el || el.hidden; };
    return {
      ready: v.ready, error: v.error, bones: v.bones, boneNames: v.boneNames,
      skinnedMeshes: v.skinnedMeshes, meshes: v.meshes, triangles: v.triangles,
      morphTargets: v.morphTargets, poses: v.poses, mapped: v.mapped, renders: v.renders,
      view: v.view,
      webglRenderer: renderer,
      poseControlsHidden: hidden('#pose-controls'), morphControlsHidden: hidden('#morph-controls'),
      faceViewHidden: hidden('[data-view="face"]'),
      morphSliders: Array.from(document.querySelectorAll('#morph-sliders input')).map((i) => i.dataset.morph),
      canvas: canvas ? { width: canvas.width, height: canvas.height } : null,
    };
  });
  const result = { ...state, loadMs, shots: {} };
  const canvas = page.locator('#viewer-stage canvas');
  const shot = async (name, locator = canvas) => {
    const file = path.join(job.out, `${job.name}_${name}.png`);
    await locator.screenshot({ path: file });
    result.shots[name] = file;
  };
  if (state.ready) {
    await frames(page);
    await shot('before');
    const pose = job.pose || 'arms_up';
    const button = page.locator(`#pose-controls [data-pose="${pose}"]`);
    if (!state.poseControlsHidden && await button.isVisible()) {
      await button.click();
      await page.waitForFunction((p) => window.avatarViewer.pose === p && window.avatarViewer.poseWeight >= 1,
                                 pose, { timeout: 30_000 });
      if (job.freeze !== undefined && job.freeze !== null) {
        await page.evaluate((t) => window.avatarViewer.setTime(t), job.freeze);
      }
      await frames(page, 3);
      result.poseClicked = pose;
      await shot('after');
    }
    const morph = job.morph || 'jawOpen';
    if (state.morphTargets.includes(morph) && !state.faceViewHidden) {
      await page.locator('[data-view="face"]').click();
      await frames(page);
      await shot('face_before');
      await page.locator(`#morph-sliders input[data-morph="${morph}"]`).fill('1');
      await frames(page);
      await shot('face_after');
      result.morphSet = morph;
      if (job.keepFaceView !== true) {
        await page.locator('[data-view="body"]').click();
        await frames(page);
      }
    }
  }
  if (job.fullPage !== false) {
    const file = path.join(job.out, `${job.name}_page.png`);
    await page.screenshot({ path: file, fullPage: true });
    result.shots.page = file;
  }
  Object.assign(result, log);
  await page.close();
  return result;
}

async function galleryJob(context, job) {
  const { page, log } = await openPage(context, job);
  await page.waitForFunction(() => window.avatarGallery && window.avatarGallery.ready, null,
                             { timeout: LOAD_TIMEOUT_MS });
  const rows = () => page.evaluate(() => Array.from(document.querySelectorAll('#gallery-table tbody tr')).map((tr) => ({
    key: tr.dataset.key,
    status: tr.dataset.status,
    statusText: tr.cells[3].textContent.trim(),
    error: tr.cells[6].textContent.trim(),
    href: (tr.querySelector('a') || {}).getAttribute ? tr.querySelector('a').getAttribute('href') : null,
    thumb: !!tr.querySelector('img.thumb'),
    thumbLoaded: !!tr.querySelector('img.thumb') && tr.querySelector('img.thumb').naturalWidth > 0,
  })));
  const result = { initial: await rows() };
  const sortKey = job.sortKey || 'seconds';
  const header = page.locator(`#gallery-table th[data-key="${sortKey}"] button`);
  await header.click();
  result.ascending = (await rows()).map((r) => r.key);
  await header.click();
  result.descending = (await rows()).map((r) => r.key);
  result.ariaSort = await page.locator(`#gallery-table th[data-key="${sortKey}"]`).getAttribute('aria-sort');
  if (job.fullPage !== false) {
    const file = path.join(job.out, `${job.name}_page.png`);
    await page.screenshot({ path: file, fullPage: true });
    result.shots = { page: file };
  }
  Object.assign(result, log);
  await page.close();
  return result;
}

async function main() {
  const spec = JSON.parse(fs.readFileSync(process.argv[2], 'utf8'));
  const userDataDir = fs.mkdtempSync(path.join(os.tmpdir(), 'avatar-chromium-'));
  const context = await chromium.launchPersistentContext(userDataDir, {
    executablePath: spec.chromium || '/usr/bin/chromium',
    headless: true,
    args: ARGS,
    viewport: { width: spec.width || 1280, height: spec.height || 900 },
    deviceScaleFactor: 1,
    offline: false,  // requests are blocked by the route above, and reported
  });
  const results = {};
  try {
    for (const job of spec.jobs) {
      fs.mkdirSync(job.out, { recursive: true });
      try {
        results[job.name] = job.kind === 'gallery' ? await galleryJob(context, job) : await viewerJob(context, job);
      } catch (err) {
        results[job.name] = { failed: String(err && err.stack || err) };
      }
    }
  } finally {
    await context.close();
    fs.rmSync(userDataDir, { recursive: true, force: true });
  }
  process.stdout.write(JSON.stringify(results, null, 1) + '\n');
}

main().catch((err) => {
  process.stderr.write(String(err && err.stack || err) + '\n');
  process.exit(1);
});
