// Validate one self-contained GLB with the Khronos glTF validator.
// Usage: node tools/gltf-validator/validate.mjs FILE.glb
// Prints the validator's JSON report on stdout.
// Exit: 0 no errors, 1 errors in the report, 2 usage, IO or validator failure.
import { readFile } from 'node:fs/promises';
import { basename } from 'node:path';
import validator from 'gltf-validator';

const args = process.argv.slice(2);
if (args.length !== 1) {
  console.error('usage: node validate.mjs FILE.glb');
  process.exit(2);
}

let bytes;
try {
  bytes = new Uint8Array(await readFile(args[0]));
} catch (err) {
  console.error(`cannot read ${args[0]}: ${err.message}`);
  process.exit(2);
}

let report;
try {
  report = await validator.validateBytes(bytes, {
    uri: basename(args[0]),
    maxIssues: 0, // no limit
    externalResourceFunction: (uri) =>
      Promise.reject(new Error(`external resource not allowed: ${uri}`)),
  });
} catch (err) {
  console.error(`validator failed: ${err}`);
  process.exit(2);
}

process.stdout.write(JSON.stringify(report) + '\n');
process.exitCode = report.issues.numErrors > 0 ? 1 : 0;
