#!/usr/bin/env node
// Runs the Khronos glTF-Validator (npm package `gltf-validator`, installed by tools/setup.sh into
// tools/node) on each file given; prints one report JSON per file on stdout and exits 1 when any
// report has errors, 2 on a usage or I/O problem.
//   node tools/validate_gltf.mjs out.glb [more.glb ...]
import { createRequire } from 'node:module';
import { readFile } from 'node:fs/promises';
import path from 'node:path';
import { fileURLToPath } from 'node:url';

const here = path.dirname(fileURLToPath(import.meta.url));
const require = createRequire(path.join(here, 'node', 'package.json'));
let validator;
try {
  validator = require('gltf-validator');
} catch (e) {
  console.error(`validate_gltf: gltf-validator is not installed (run tools/setup.sh): ${e.message}`);
  process.exit(2);
}
const files = process.argv.slice(2);
if (files.length === 0) {
  console.error('usage: node tools/validate_gltf.mjs FILE.glb|FILE.gltf ...');
  process.exit(2);
}
let failed = false;
for (const file of files) {
  let bytes;
  try {
    bytes = await readFile(file);
  } catch (e) {
    console.error(`validate_gltf: ${file}: ${e.message}`);
    process.exit(2);
  }
  const dir = path.dirname(file);
  const report = await validator.validateBytes(new Uint8Array(bytes), {
    uri: path.basename(file),
    maxIssues: 0,
    externalResourceFunction: (uri) =>
      readFile(path.join(dir, decodeURIComponent(uri))).then((b) => new Uint8Array(b)),
  });
  console.log(JSON.stringify(report));
  if (report.issues.numErrors > 0) {
    failed = true;
    console.error(`validate_gltf: ${file}: ${report.issues.numErrors} error(s)`);
  }
}
process.exit(failed ? 1 : 0);
