// Validate a .gltf/.glb with Khronos' glTF-Validator (npm package gltf-validator); prints the JSON report.
// Usage: NODE_PATH=.tools/node_modules node scripts/gltf_validate.js FILE
const fs = require("fs");
const path = require("path");
const validator = require("gltf-validator");
const file = process.argv[2];
const data = new Uint8Array(fs.readFileSync(file));
validator.validateBytes(data, {
  uri: path.basename(file),
  maxIssues: 1000,
  externalResourceFunction: (uri) => Promise.reject(new Error(`external resource ${uri} not allowed`)),
}).then((report) => {
  process.stdout.write(JSON.stringify(report, null, 1));
}).catch((err) => { console.error(String(err)); process.exit(1); });
