export {
  WebGLRenderer, Scene, PerspectiveCamera, Color, Vector3, Vector4,
  BufferGeometry, BufferAttribute, InstancedBufferGeometry, InstancedBufferAttribute,
  ShaderMaterial, MeshBasicMaterial, Mesh, PlaneGeometry, SphereGeometry, ConeGeometry,
  ColorManagement, LinearSRGBColorSpace, DoubleSide, REVISION,
} from 'three';
export { OrbitControls } from 'three/examples/jsm/controls/OrbitControls.js';
export { LineSegments2 } from 'three/examples/jsm/lines/LineSegments2.js';
export { LineSegmentsGeometry } from 'three/examples/jsm/lines/LineSegmentsGeometry.js';
export { LineMaterial } from 'three/examples/jsm/lines/LineMaterial.js';
