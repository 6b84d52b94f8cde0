// The part of three.js that the avatar viewer uses, bundled by scripts/vendor_three.py with
// esbuild into ONE classic (non-module) minified script, avatar/viewer/assets/three-viewer.min.js,
// that defines the global `AvatarThree`. Named imports let esbuild drop the unused parts of three
// (WebGPU, TSL nodes, most geometries, ...). Add a name here when the viewer needs one, then run
// `python scripts/vendor_three.py`.
export {
  AmbientLight, Box3, CircleGeometry, Color, DirectionalLight, Euler, HemisphereLight, MathUtils,
  Matrix4, Mesh, MeshStandardMaterial, NeutralToneMapping, NoToneMapping, Object3D,
  PerspectiveCamera, Quaternion, REVISION, SRGBColorSpace, Scene, Sphere, Vector3, WebGLRenderer,
} from 'three';
export { GLTFLoader } from 'three/examples/jsm/loaders/GLTFLoader.js';
export { OrbitControls } from 'three/examples/jsm/controls/OrbitControls.js';
