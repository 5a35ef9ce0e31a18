## dam_live for Godot 4: drive a MeshInstance3D's blend shapes from dam_live.
##
## Two sources:
## - VMC over UDP (default): run `dam-live serve --vmc 127.0.0.1:39539`
##   (or `dam-live say "Hello" --vmc 127.0.0.1:39539`). Parses OSC bundles of
##   /VMC/Ext/Blend/Val (string name, float value) and applies the frame at
##   /VMC/Ext/Blend/Apply.
## - WebSocket JSON frames: run `dam-live serve --ws 127.0.0.1:8765` and set
##   source to WEBSOCKET. Reconnects with backoff when the server goes away.
##
## Names are matched to the mesh's blend shapes exactly, then ignoring case,
## "_L"/"_R" suffixes and a namespace prefix, so ARKit names drive a
## "Perfect Sync" rig spelled jawOpen, JawOpen or mouthSmile_L alike.
extends Node

enum Source { VMC, WEBSOCKET }

## The mesh whose blend shapes are driven.
@export var mesh: MeshInstance3D
@export var source: Source = Source.VMC
## VMC "Marionette" port.
@export var vmc_port: int = 39539
## "127.0.0.1" for a sender on this machine, "0.0.0.0" for the LAN.
@export var vmc_bind_address: String = "127.0.0.1"
@export var websocket_url: String = "ws://127.0.0.1:8765/"
## Shared secret of `dam-live serve --token` (sent in the hello message).
@export var token: String = ""
## Only this stream's frames (empty: any).
@export var stream: String = ""
@export_range(0.0, 2.0) var strength: float = 1.0

const BLEND_VAL_ADDRESS := "/VMC/Ext/Blend/Val"
const BLEND_APPLY_ADDRESS := "/VMC/Ext/Blend/Apply"
const MAX_BUNDLE_DEPTH := 8
const MAX_NAMES := 1024  # bounds memory if Apply never comes
const MAX_PACKETS_PER_FRAME := 4096

var _udp := PacketPeerUDP.new()
var _ws := WebSocketPeer.new()
var _pending := {}
var _index_cache := {}
var _ws_open := false
var _backoff := 0.5
var _retry_at := -1.0


func _ready() -> void:
	if source == Source.VMC:
		var err := _udp.bind(vmc_port, vmc_bind_address)
		if err != OK:
			push_error("dam_live: cannot listen on udp %s:%d (%s)" % [vmc_bind_address, vmc_port, error_string(err)])
	else:
		_connect_ws()


func _exit_tree() -> void:
	_udp.close()
	_ws.close()


func _process(_delta: float) -> void:
	if source == Source.VMC:
		_poll_vmc()
	else:
		_poll_ws()


# -- VMC over UDP ---------------------------------------------------------------

func _poll_vmc() -> void:
	var frame = null
	var budget := MAX_PACKETS_PER_FRAME
	while _udp.get_available_packet_count() > 0 and budget > 0:
		budget -= 1
		var packet := _udp.get_packet()
		var messages := []
		if not _parse_osc(packet, 0, packet.size(), 0, messages):
			continue  # malformed: skipped
		for message in messages:
			var args: Array = message[1]
			if message[0] == BLEND_VAL_ADDRESS:
				if args.size() == 2 and args[0] is String and args[1] is float and is_finite(args[1]):
					if _pending.has(args[0]) or _pending.size() < MAX_NAMES:
						_pending[args[0]] = args[1]
			elif message[0] == BLEND_APPLY_ADDRESS:
				frame = _pending
				_pending = {}
	if frame != null:
		_apply(frame)


func _u32(b: PackedByteArray, at: int) -> int:
	return (b[at] << 24) | (b[at + 1] << 16) | (b[at + 2] << 8) | b[at + 3]


func _f32(b: PackedByteArray, at: int) -> float:
	# OSC is big-endian; decode_float reads little-endian.
	return PackedByteArray([b[at + 3], b[at + 2], b[at + 1], b[at]]).decode_float(0)


## [text, next offset] of the OSC string at `at`, or null.
func _osc_string(b: PackedByteArray, at: int, end: int):
	var nul := b.find(0, at)
	if nul < 0 or nul >= end:
		return null
	return [b.slice(at, nul).get_string_from_utf8(), at + ((nul - at + 4) & ~3)]


## Appends [address, args] of every message in the packet to `out`; false if malformed.
func _parse_osc(b: PackedByteArray, offset: int, length: int, depth: int, out: Array) -> bool:
	var end := offset + length
	if length > 0 and b[offset] == 35:  # "#": a bundle
		if length < 16 or b.slice(offset, offset + 7).get_string_from_ascii() != "#bundle" or b[offset + 7] != 0:
			return false
		if depth >= MAX_BUNDLE_DEPTH:
			return false
		var pos := offset + 16  # tag and time tag
		while pos < end:
			if pos + 4 > end:
				return false
			var size := _u32(b, pos)
			if size <= 0 or size % 4 != 0 or pos + 4 + size > end:
				return false
			if not _parse_osc(b, pos + 4, size, depth + 1, out):
				return false
			pos += 4 + size
		return true
	if length == 0 or length % 4 != 0:
		return false
	var address = _osc_string(b, offset, end)
	if address == null or not address[0].begins_with("/"):
		return false
	var at: int = address[1]
	var args := []
	if at < end:
		var tags = _osc_string(b, at, end)
		if tags == null or not tags[0].begins_with(","):
			return false
		at = tags[1]
		for tag in tags[0].substr(1):
			match tag:
				"f":
					if at + 4 > end:
						return false
					args.append(_f32(b, at))
					at += 4
				"i":
					if at + 4 > end:
						return false
					var value := _u32(b, at)
					args.append(value - 0x100000000 if value >= 0x80000000 else value)
					at += 4
				"s":
					var text = _osc_string(b, at, end)
					if text == null:
						return false
					args.append(text[0])
					at = text[1]
				"T":
					args.append(true)
				"F":
					args.append(false)
				"N":
					args.append(null)
				_:
					return false  # VMC blend shapes use only s and f
	out.append([address[0], args])
	return true


# -- WebSocket JSON frames ---------------------------------------------------------

func _connect_ws() -> void:
	_ws = WebSocketPeer.new()
	_ws_open = false
	var err := _ws.connect_to_url(websocket_url)
	if err != OK:
		push_warning("dam_live: cannot connect to %s (%s)" % [websocket_url, error_string(err)])


func _poll_ws() -> void:
	_ws.poll()
	var state := _ws.get_ready_state()
	if state == WebSocketPeer.STATE_OPEN:
		if not _ws_open:
			_ws_open = true
			_backoff = 0.5
			var hello := {"type": "hello", "format": "json"}
			if token != "":
				hello["token"] = token
			_ws.send_text(JSON.stringify(hello))
		var frame = null
		while _ws.get_available_packet_count() > 0:
			var packet := _ws.get_packet()
			if not _ws.was_string_packet():
				continue  # binary frames: ask for "json"
			var message = JSON.parse_string(packet.get_string_from_utf8())
			if message is Dictionary:
				var weights = _frame_weights(message)
				if weights != null:
					frame = weights
		if frame != null:
			_apply(frame)
	elif state == WebSocketPeer.STATE_CLOSED:
		var now := Time.get_ticks_msec() / 1000.0
		if _retry_at < 0.0:
			_retry_at = now + _backoff
			_backoff = minf(_backoff * 2.0, 5.0)
		elif now >= _retry_at:
			_retry_at = -1.0
			_connect_ws()


## The weights of a "frame" (or a "frames" holding our stream), else null.
func _frame_weights(message: Dictionary):
	var kind = message.get("type")
	if kind == "frames" and message.get("frames") is Array:
		for item in message["frames"]:
			if item is Dictionary and (stream == "" or item.get("stream") == stream):
				return _frame_weights(item) if item.get("type") == "frame" else null
		return null
	if kind != "frame" or not (message.get("weights") is Dictionary):
		return null
	if stream != "" and message.get("stream") != stream:
		return null
	return message["weights"]


# -- blend shapes ----------------------------------------------------------------------

func _apply(frame: Dictionary) -> void:
	if mesh == null:
		return
	for shape_name in frame:
		var value = frame[shape_name]
		if not (value is float or value is int):
			continue
		var index := _blend_index(String(shape_name))
		if index >= 0:
			mesh.set_blend_shape_value(index, clampf(float(value) * strength, 0.0, 1.0))


func _blend_index(shape_name: String) -> int:
	if _index_cache.has(shape_name):
		return _index_cache[shape_name]
	var index := mesh.find_blend_shape_by_name(shape_name)
	if index < 0 and mesh.mesh is ArrayMesh:
		var key := _key(shape_name)
		for i in mesh.get_blend_shape_count():
			if _key(String(mesh.mesh.get_blend_shape_name(i))) == key:
				index = i
				break
	_index_cache[shape_name] = index
	return index


## "blendShape1.mouthSmile_L" -> "mouthsmileleft": the spelling-free key.
static func _key(shape_name: String) -> String:
	var text := shape_name.strip_edges()
	var dot := text.rfind(".")
	if dot >= 0 and text.length() - dot - 1 > 1:
		text = text.substr(dot + 1)
	var key := text.to_lower().replace("-", "_").replace(" ", "_").replace(".", "_")
	if key.ends_with("_l"):
		key = key.substr(0, key.length() - 2) + "left"
	elif key.ends_with("_r"):
		key = key.substr(0, key.length() - 2) + "right"
	return key.replace("_", "")
