// Validates glb files with the Khronos glTF-Validator; prints one JSON line per file:
// {"file", "errors", "warnings", "infos", "messages": [first 20 issues]}.
import fs from "fs";
import validator from "gltf-validator";
for (const f of process.argv.slice(2)) {
  const r = await validator.validateBytes(new Uint8Array(fs.readFileSync(f)), { maxIssues: 100 });
  const i = r.issues;
  console.log(JSON.stringify({ file: f, errors: i.numErrors, warnings: i.numWarnings, infos: i.numInfos,
    messages: i.messages.slice(0, 20).map((m) => `${m.severity} ${m.code} ${m.pointer || ""}: ${m.message}`) }));
}
