// Decodes SPZ blobs with the reader CesiumJS uses (@spz-loader/core, unpacked as CesiumJS does:
// no change of axes) and prints each as one JSON line of plain arrays. Usage: node spz_decode.mjs FILE...
process.type = "renderer"; // its Node.js branch is broken (createRequire from a stub); the browser one works
const { loadSpz } = await import("@spz-loader/core");
const fs = await import("fs");
for (const f of process.argv.slice(2)) {
  const g = await loadSpz(new Uint8Array(fs.readFileSync(f)), { unpackOptions: { coordinateSystem: "UNSPECIFIED" } });
  const a = (x) => Array.from(x);
  console.log(JSON.stringify({ numPoints: g.numPoints, shDegree: g.shDegree, antialiased: g.antialiased,
    positions: a(g.positions), rotations: a(g.rotations), scales: a(g.scales), alphas: a(g.alphas),
    colors: a(g.colors), sh: a(g.sh) }));
}
